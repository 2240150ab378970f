/* Selection for Algorithm 2 on the device: which coefficients can be among the tau largest.
 *
 * Tensor t (of the B x K projected data points) is `rows` rows of VP floats in S, in the device
 * layout (light, patch texel, view padded to VP, a multiple of 16); columns v >= V are padding and
 * never count. A coefficient's key is its magnitude's IEEE pattern (as_uint(x) & 0x7fffffff),
 * monotone in |x|. `histogram` counts, among the keys whose top bits (key >> pshift) equal the
 * tensor's prefix, the 11-bit field (key >> sshift) & (NB - 1): level 1 (pshift 31, prefix 0)
 * buckets every coefficient by its top 11 bits, levels 2 and 3 split one dense bucket by the next
 * 11 and the last 9 bits. The host picks each tensor's cut key from these counts (run on every
 * `stride`-th row for an estimate, or on all rows), `compact` gathers every coefficient whose key
 * is at or above the cut and sums the squares of all the others directly (never total minus
 * kept), and `finish` does the exact rule on the candidates. With r > 0 (`block16`) both read
 * tensors that are never written out: each row mixed from r angular rows (the screening's estimate).
 */
#ifndef NB
#define NB 2048
#endif
#ifdef USE_DOUBLE
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
typedef double acc_t;
typedef double8 acc8_t;
#else
typedef float acc_t;
typedef float8 acc8_t;
#endif

/* Columns v0 .. v0 + 15 of row `row` (light l = row / P, texel i) of tensor t: read from S, or
 * with r > 0 mixed on the fly from the r angular rows of light l (the screening's estimate,
 * sparsebtf.screen), E[t][l][i][v] = sum_q M[t][i][q] S[t][l][q][v] (S then holds r rows of VP
 * floats per light row, zero padded, so E's padding is zero too). */
static inline void block16(__global const float *S, __global const float *M, const int r, const int t,
                           const int rows, const int row, const int v0, const int VP_, float16 *out)
{
    if (r == 0) { *out = *(__global const float16 *)(S + ((long)t * rows + row) * VP_ + v0); return; }
    const int l = row / (P1 * P2), i = row - l * (P1 * P2);
    __global const float *a = S + ((long)t * (rows / (P1 * P2)) + l) * r * VP_ + v0;
    __global const float *m = M + ((long)t * (P1 * P2) + i) * r;
    float16 acc = 0;
    for (int q = 0; q < r; ++q) acc = m[q] * *(__global const float16 *)(a + (long)q * VP_) + acc;
    *out = acc;
}

/* Bucket counts of chunk c of tensor t over rows c*chunk, c*chunk + stride, ...: keys with
 * (key >> pshift) == prefix[t], counted by (key >> sshift) & (NB - 1). */
__kernel void histogram(__global const float *S, __global const float *M, const int r, const int rows,
                        const int chunk, const int stride, const int VP_, const int V_, __global const uint *prefix,
                        const uint pshift, const uint sshift, __global int *hist_n)
{
    const int c = get_global_id(0), t = get_global_id(1), nchunks = get_global_size(0);
    __global int *hn = hist_n + ((long)t * nchunks + c) * NB;
    for (int q = 0; q < NB; ++q) hn[q] = 0;
    const uint pre = prefix[t];
    const int r1 = (c + 1) * chunk < rows ? (c + 1) * chunk : rows;
    for (int row = c * chunk; row < r1; row += stride) {
        for (int v0 = 0; v0 < V_; v0 += 16) {
            float16 x;
            block16(S, M, r, t, rows, row, v0, VP_, &x);
            const float *xs = (const float *)&x;
            const int vend = V_ - v0 < 16 ? V_ - v0 : 16;
            for (int j = 0; j < vend; ++j) {
                const uint key = as_uint(xs[j]) & 0x7fffffffu;
                if ((key >> pshift) == pre) hn[(key >> sshift) & (NB - 1)] += 1;
            }
        }
    }
}

/* Sum the per-chunk histograms of each tensor: out[t][q] over chunks. */
__kernel void hist_reduce(__global const int *hist_n, const int nchunks, __global long *out_n)
{
    const int q = get_global_id(0), t = get_global_id(1);
    long n = 0;
    for (int c = 0; c < nchunks; ++c) n += hist_n[((long)t * nchunks + c) * NB + q];
    out_n[(long)t * NB + q] = n;
}

/* One 16-column block *x of row `row` of tensor t: every coefficient whose key is >= ct is a
 * candidate, claimed into a slot with an atomic counter per tensor (the finish orders them by
 * magnitude, then index, so claim order does not matter; slots past cap[t] are counted, not
 * written); the squares of all the others are summed directly (never total minus kept), into the
 * 8 lanes of e8 for a block without a candidate (nearly all: tau of millions), else into e. */
static inline void take16(const float16 *x, const uint ct, const int t, const int row, const int v0, const int VP_,
                          const int V_, __global const int *cap, __global const long *base,
                          __global volatile int *fill, __global float *vals, __global int *idx, acc_t *e, acc8_t *e8)
{
    const int16 hit = (as_uint16(*x) & 0x7fffffffu) >= (uint16)(ct);  /* no fabs(): a call on pip's PoCL */
    const int8 h8 = hit.lo | hit.hi;
    const int4 h4 = h8.lo | h8.hi;
    const int2 h2 = h4.lo | h4.hi;
    if ((h2.x | h2.y) == 0) {  /* no candidate in the block (padding is zero) */
        /* squares in 8 acc_t lanes, widened lane by lane (convert_double8 is a call on pip's
         * PoCL; a vector of casts compiles to one widening instruction) */
        const acc8_t lo = (acc8_t)((acc_t)x->s0, (acc_t)x->s1, (acc_t)x->s2, (acc_t)x->s3,
                                   (acc_t)x->s4, (acc_t)x->s5, (acc_t)x->s6, (acc_t)x->s7);
        const acc8_t hi = (acc8_t)((acc_t)x->s8, (acc_t)x->s9, (acc_t)x->sa, (acc_t)x->sb,
                                   (acc_t)x->sc, (acc_t)x->sd, (acc_t)x->se, (acc_t)x->sf);
        *e8 += lo * lo + hi * hi;
        return;
    }
    const int vend = V_ - v0 < 16 ? V_ - v0 : 16;
    const float *xs = (const float *)x;
    for (int j = 0; j < vend; ++j) {
        const float xv = xs[j];
        if ((as_uint(xv) & 0x7fffffffu) >= ct) {
            const int slot = atomic_inc(&fill[t]);
            if (slot < cap[t]) { vals[base[t] + slot] = xv; idx[base[t] + slot] = row * VP_ + v0 + j; }
        } else {
            *e += (acc_t)xv * (acc_t)xv;
        }
    }
}

static inline acc_t lanes8(const acc8_t *e8)
{
    return ((e8->s0 + e8->s1) + (e8->s2 + e8->s3)) + ((e8->s4 + e8->s5) + (e8->s6 + e8->s7));
}

/* Gather every coefficient whose key is >= cut[t] (never 0: exact zeros are never needed) of
 * chunk c of tensor t (`take16`, 16 columns at a time) and write the direct sum of squares of the
 * chunk's other coefficients to rest[t][c]. */
__kernel void compact(__global const float *S, const int rows, const int chunk, const int VP_, const int V_,
                      __global const uint *cut, __global const int *cap, __global const long *base,
                      __global volatile int *fill, __global float *vals, __global int *idx, __global acc_t *rest)
{
    const int c = get_global_id(0), t = get_global_id(1), nchunks = get_global_size(0);
    const int r1 = (c + 1) * chunk < rows ? (c + 1) * chunk : rows;
    acc_t e = 0;
    acc8_t e8 = (acc8_t)(0);
    for (int row = c * chunk; row < r1; ++row)
        for (int v0 = 0; v0 < VP_; v0 += 16) {
            const float16 x = *(__global const float16 *)(S + ((long)t * rows + row) * VP_ + v0);
            take16(&x, cut[t], t, row, v0, VP_, V_, cap, base, fill, vals, idx, &e, &e8);
        }
    rest[(long)t * nchunks + c] = e + lanes8(&e8);
}

/* `compact` of the screening's mixed tensors (block16 with r > 0; r <= RMAX, set by the host), light row l of
 * tensor t per work-item, its energy to rest[t][l]. Column v of light row l is M_t (P x r) times
 * the r values a_v = S[t][l][:][v], so |E[i][v]| <= bound[t] |a_v| with bound[t] >= the largest
 * row norm of M_t: a block of 16 columns whose bound is below the cut in every column holds no
 * candidate, and its energy over all P texels is sum_v a_v^T G_t a_v (G_t = M_t^T M_t, r x r),
 * without mixing its P rows. Only the other blocks are mixed, exactly as block16 does. The bound
 * is widened by 1e-3 for rounding (a mixed value carries at most about r^1.5 units of it). */
__kernel void compact_mixed(__global const float *S, __global const float *M, __global const float *G,
                            __global const float *bound, const int r, const int VP_, const int V_,
                            __global const uint *cut, __global const int *cap, __global const long *base,
                            __global volatile int *fill, __global float *vals, __global int *idx,
                            __global acc_t *rest)
{
    const int l = get_global_id(0), t = get_global_id(1), n3 = get_global_size(0);
    const float lim = as_float(cut[t]) / (1.001f * bound[t]);
    __global const float *a = S + ((long)t * n3 + l) * r * VP_;
    __global const float *g = G + (long)t * r * r;
    acc_t e = 0;
    acc8_t e8 = (acc8_t)(0);
    float16 av[RMAX];
    for (int v0 = 0; v0 < VP_; v0 += 16) {
        float16 n2 = 0;
        for (int q = 0; q < r; ++q) {
            av[q] = *(__global const float16 *)(a + (long)q * VP_ + v0);
            n2 = av[q] * av[q] + n2;
        }
        const int16 near = n2 >= (float16)(lim * lim);
        const int8 h8 = near.lo | near.hi;
        const int4 h4 = h8.lo | h8.hi;
        const int2 h2 = h4.lo | h4.hi;
        if ((h2.x | h2.y) == 0) {
            float16 quad = 0;  /* a^T G a per column */
            for (int q = 0; q < r; ++q) {
                float16 ga = 0;
                for (int u = 0; u < r; ++u) ga = g[q * r + u] * av[u] + ga;
                quad = av[q] * ga + quad;
            }
            const acc8_t lo = (acc8_t)((acc_t)quad.s0, (acc_t)quad.s1, (acc_t)quad.s2, (acc_t)quad.s3,
                                       (acc_t)quad.s4, (acc_t)quad.s5, (acc_t)quad.s6, (acc_t)quad.s7);
            const acc8_t hi = (acc8_t)((acc_t)quad.s8, (acc_t)quad.s9, (acc_t)quad.sa, (acc_t)quad.sb,
                                       (acc_t)quad.sc, (acc_t)quad.sd, (acc_t)quad.se, (acc_t)quad.sf);
            e8 += lo + hi;
            continue;
        }
        for (int i = 0; i < P1 * P2; ++i) {
            __global const float *m = M + ((long)t * (P1 * P2) + i) * r;
            float16 x = 0;
            for (int q = 0; q < r; ++q) x = m[q] * av[q] + x;
            take16(&x, cut[t], t, l * (P1 * P2) + i, v0, VP_, V_, cap, base, fill, vals, idx, &e, &e8);
        }
    }
    rest[(long)t * n3 + l] = e + lanes8(&e8);
}

/* (|a|, ia) sorts before (|b|, ib): larger magnitude first, then lower index - the reference's order.
 * Non-negative floats order as their bit patterns. */
static inline int before(const float a, const int ia, const float b, const int ib)
{
    const uint ma = as_uint(a) & 0x7fffffffu, mb = as_uint(b) & 0x7fffffffu;
    return ma > mb || (ma == mb && ia < ib);
}

/* The exact finish of tensor t on its candidates (slots base[t] .. base[t] + got[t]): device
 * indices (light, texel, view padded) become canonical flat indices (texel, light, view), the
 * candidates are merge-sorted into the reference order (in place, `sv`/`si` as scratch), and
 * curve[t][c] = rest + (sum of squares of sorted candidates c.. m-1, summed from the end) is the
 * discarded energy at every count c <= tau, where m = min(got, tau) and rest holds the energy
 * below the cut plus that of candidates past tau - all direct sums, never total minus kept.
 * count[t] is the smallest c with curve <= eps_sum (m if none); a tensor whose whole energy is
 * within eps_sum (or tau = 0) keeps nothing and its curve is flat at that energy.
 */
__kernel void finish(__global float *vals, __global int *idx, __global const long *base, __global const int *got,
                     __global const acc_t *rest_parts, const int nchunks, __global float *sv, __global int *si,
                     const int tau, const acc_t eps_sum, const int PP, const int VP_, const int n3, const int n4,
                     __global int *count, __global acc_t *tail, __global acc_t *curve)
{
    const int t = get_global_id(0);
    const int m_all = got[t];
    __global float *v = vals + base[t];
    __global int *ix = idx + base[t];
    __global float *tv = sv + base[t];
    __global int *ti = si + base[t];
    for (int i = 0; i < m_all; ++i) {
        const int d = ix[i], l = d / (PP * VP_), rem = d - l * (PP * VP_), p = rem / VP_;
        ix[i] = (p * n3 + l) * n4 + (rem - p * VP_);
    }
    __global float *av = v, *bv = tv;
    __global int *ai = ix, *bi = ti;
    for (int w = 1; w < m_all; w *= 2) {  /* bottom-up merge sort, ping-pong between the two arrays */
        for (int lo = 0; lo < m_all; lo += 2 * w) {
            const int mid = lo + w < m_all ? lo + w : m_all, hi = lo + 2 * w < m_all ? lo + 2 * w : m_all;
            int i = lo, j = mid, k = lo;
            while (i < mid && j < hi) {
                if (before(av[j], ai[j], av[i], ai[i])) { bv[k] = av[j]; bi[k] = ai[j]; ++j; }
                else { bv[k] = av[i]; bi[k] = ai[i]; ++i; }
                ++k;
            }
            for (; i < mid; ++i, ++k) { bv[k] = av[i]; bi[k] = ai[i]; }
            for (; j < hi; ++j, ++k) { bv[k] = av[j]; bi[k] = ai[j]; }
        }
        __global float *sf = av; av = bv; bv = sf;
        __global int *sn = ai; ai = bi; bi = sn;
    }
    if (av != v)
        for (int i = 0; i < m_all; ++i) { v[i] = av[i]; ix[i] = ai[i]; }
    acc_t r = 0;
    for (int c = 0; c < nchunks; ++c) r += rest_parts[(long)t * nchunks + c];
    const int m = m_all < tau ? m_all : tau;
    for (int i = m; i < m_all; ++i) r += (acc_t)v[i] * (acc_t)v[i];
    __global acc_t *cv = curve + (long)t * (tau + 1);
    acc_t s = 0;
    cv[m] = r + s;
    for (int c = m - 1; c >= 0; --c) { s += (acc_t)v[c] * (acc_t)v[c]; cv[c] = r + s; }
    for (int c = m + 1; c <= tau; ++c) cv[c] = cv[m];
    const acc_t total = cv[0];
    int n = m;
    if (total <= eps_sum || tau == 0) {
        n = 0;
        for (int c = 0; c <= tau; ++c) cv[c] = total;
    } else {
        for (int c = 0; c <= m; ++c) if (cv[c] <= eps_sum) { n = c; break; }
    }
    count[t] = n;
    tail[t] = cv[n];
}

/* Algorithm 2's membership per data point over its K tensors, the rule of
 * backends.base.choose_dictionary: fewest coefficients; among those the lowest discarded energy,
 * energies within rtol of the lowest counting as equal; then the lowest index. */
__kernel void choose(__global const int *count, __global const acc_t *tail, const int K, const acc_t rtol,
                     __global int *choice)
{
    const int i = get_global_id(0);
    int best = count[(long)i * K];
    for (int k = 1; k < K; ++k) best = count[(long)i * K + k] < best ? count[(long)i * K + k] : best;
    acc_t tmin = 0;
    int first = 1;
    for (int k = 0; k < K; ++k)
        if (count[(long)i * K + k] == best && (first || tail[(long)i * K + k] < tmin)) { tmin = tail[(long)i * K + k]; first = 0; }
    const acc_t lim = tmin + rtol * (tmin < 0 ? -tmin : tmin);
    int pick = 0;
    for (int k = K - 1; k >= 0; --k)
        if (count[(long)i * K + k] == best && tail[(long)i * K + k] <= lim) pick = k;
    choice[i] = pick;
}
