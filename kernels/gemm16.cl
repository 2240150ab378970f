/* CPU-oriented GEMM with explicit float16 register tiles: C = A (M x K) * B (K x N).
 *
 * Each work-item computes 8 rows x 32 columns held in 16 float16 accumulators; N, ldb and ldc
 * must be multiples of 32 and operand offsets multiples of 16 floats (64-byte aligned vector
 * access). Rows past M are guarded. Batch i adds (i / inner) * s_o + (i % inner) * s_i to each
 * operand's offset. Plain a * b + c and direct vector pointer access: pip's PoCL 3.0 does not
 * inline fma() or vload16. Launch with local size (1, 1, 1) on CPU devices.
 */
__kernel void gemm16(
    __global const float *A, __global const float *B, __global float *C,
    const long oa, const long ob, const long oc,
    const int M, const int N, const int K, const int lda, const int ldb, const int ldc, const int inner,
    const long sa_o, const long sa_i, const long sb_o, const long sb_i, const long sc_o, const long sc_i,
    const int mt)
{
    /* mt row tiles per work-item, row tiles fastest: one work-item sweeps a column panel of B
     * (K x 32, L1-resident) down mt * 8 rows, so per-work-item overhead is paid once per panel. */
    const int n0 = get_global_id(1) * 32;
    const int i = get_global_id(2);
    const int io = i / inner, ii = i % inner;
    __global const float *abase = A + oa + io * sa_o + ii * sa_i;
    __global const float *b = B + ob + io * sb_o + ii * sb_i + n0;
    __global float *cbase = C + oc + io * sc_o + ii * sc_i + n0;
    for (int t = 0; t < mt; ++t) {
        const int m0 = (get_global_id(0) * mt + t) * 8;
        if (m0 >= M) return;
        __global const float *a = abase + (long)m0 * lda;
        __global float *c = cbase + (long)m0 * ldc;
        const int rows = (M - m0) < 8 ? (M - m0) : 8;
        float16 c00 = 0, c01 = 0, c10 = 0, c11 = 0, c20 = 0, c21 = 0, c30 = 0, c31 = 0;
        float16 c40 = 0, c41 = 0, c50 = 0, c51 = 0, c60 = 0, c61 = 0, c70 = 0, c71 = 0;
        const long l1 = rows > 1 ? lda : 0, l2 = rows > 2 ? 2L * lda : 0, l3 = rows > 3 ? 3L * lda : 0;
        const long l4 = rows > 4 ? 4L * lda : 0, l5 = rows > 5 ? 5L * lda : 0, l6 = rows > 6 ? 6L * lda : 0;
        const long l7 = rows > 7 ? 7L * lda : 0;
        for (int k = 0; k < K; ++k) {
            __global const float16 *bk = (__global const float16 *)(b + (long)k * ldb);
            const float16 b0 = bk[0], b1 = bk[1];
            float av;
            av = a[k];      c00 = av * b0 + c00; c01 = av * b1 + c01;
            av = a[l1 + k]; c10 = av * b0 + c10; c11 = av * b1 + c11;
            av = a[l2 + k]; c20 = av * b0 + c20; c21 = av * b1 + c21;
            av = a[l3 + k]; c30 = av * b0 + c30; c31 = av * b1 + c31;
            av = a[l4 + k]; c40 = av * b0 + c40; c41 = av * b1 + c41;
            av = a[l5 + k]; c50 = av * b0 + c50; c51 = av * b1 + c51;
            av = a[l6 + k]; c60 = av * b0 + c60; c61 = av * b1 + c61;
            av = a[l7 + k]; c70 = av * b0 + c70; c71 = av * b1 + c71;
        }
        __global float16 *cr;
#define STORE(r, x0, x1) if (rows > r) { cr = (__global float16 *)(c + (long)r * ldc); cr[0] = x0; cr[1] = x1; }
        STORE(0, c00, c01) STORE(1, c10, c11) STORE(2, c20, c21) STORE(3, c30, c31)
        STORE(4, c40, c41) STORE(5, c50, c51) STORE(6, c60, c61) STORE(7, c70, c71)
#undef STORE
    }
}

/* The two spatial modes of a 10 x 10 patch (or any P1 x P2), applied directly:
 * Y[a, b', v] = sum_i sum_j A1[a, i] A2[b', j] X[i, j, v] for a 16-wide block of v.
 * X and Y hold (P1 * P2) rows of ldx floats per slice; slice s is at s_o * (s / inner) + s_i * (s % inner).
 * Two small products instead of one kron(U1, U2) product: 2 P^3 instead of P^4 multiply-adds.
 */
__kernel void spatial(
    __global const float *X, __global float *Y, __constant float *A1, __constant float *A2,
    const int ldx, const int ldy, const int inner,
    const long sx_o, const long sx_i, const long sy_o, const long sy_i, const long oy)
{
    const int v0 = get_global_id(0) * 16;
    const int s = get_global_id(1);
    __global const float *x = X + (s / inner) * sx_o + (s % inner) * sx_i + v0;
    __global float *y = Y + oy + (s / inner) * sy_o + (s % inner) * sy_i + v0;
    float16 z[P1 * P2];
    for (int a = 0; a < P1; ++a)
        for (int j = 0; j < P2; ++j) {
            float16 acc = 0;
            for (int i = 0; i < P1; ++i)
                acc = A1[a * P1 + i] * ((__global const float16 *)(x + (long)(i * P2 + j) * ldx))[0] + acc;
            z[a * P2 + j] = acc;
        }
    for (int a = 0; a < P1; ++a)
        for (int bb = 0; bb < P2; ++bb) {
            float16 acc = 0;
            for (int j = 0; j < P2; ++j)
                acc = A2[bb * P2 + j] * z[a * P2 + j] + acc;
            ((__global float16 *)(y + (long)(a * P2 + bb) * ldy))[0] = acc;
        }
}

/* Magnitude histogram of each coefficient tensor, per chunk, for the selection of Algorithm 2.
 *
 * Tensor t (of the B x K projected data points) is `rows` rows of VP floats in S, in the device
 * layout (light, patch texel, view padded to VP); a chunk is `chunk` rows. The bucket of a coefficient is the top bits of its
 * magnitude's IEEE pattern (as_uint(|s|) >> SHIFT), which is monotone in |s|; pad columns
 * (view >= V) are never read. Per chunk the counts and the energies (sum of squares, in ACC, double
 * where the device has it) of every bucket go to hist_n / hist_e.
 */
#ifndef NB
#define NB 2048
#endif
#ifdef USE_DOUBLE
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
typedef double acc_t;
#else
typedef float acc_t;
#endif

__kernel void histogram(__global const float *S, const int rows, const int chunk, const int VP_, const int V_,
                        __global int *hist_n, __global acc_t *hist_e)
{
    const int c = get_global_id(0), t = get_global_id(1), nchunks = get_global_size(0);
    __global int *hn = hist_n + ((long)t * nchunks + c) * NB;
    __global acc_t *he = hist_e + ((long)t * nchunks + c) * NB;
    for (int q = 0; q < NB; ++q) { hn[q] = 0; he[q] = 0; }
    const int r1 = (c + 1) * chunk < rows ? (c + 1) * chunk : rows;
    for (int r = c * chunk; r < r1; ++r) {
        __global const float *s = S + ((long)t * rows + r) * VP_;
        for (int v = 0; v < V_; ++v) {
            const float x = s[v];
            const uint key = as_uint(fabs(x)) >> SHIFT;
            hn[key] += 1;
            he[key] += (acc_t)x * (acc_t)x;
        }
    }
}

/* Sum the per-chunk histograms of each tensor: out[t][q] over chunks (energies in acc_t). */
__kernel void hist_reduce(__global const int *hist_n, __global const acc_t *hist_e, const int nchunks,
                          __global long *out_n, __global acc_t *out_e)
{
    const int q = get_global_id(0), t = get_global_id(1);
    long n = 0;
    acc_t e = 0;
    for (int c = 0; c < nchunks; ++c) {
        const long at = ((long)t * nchunks + c) * NB + q;
        n += hist_n[at];
        e += hist_e[at];
    }
    out_n[(long)t * NB + q] = n;
    out_e[(long)t * NB + q] = e;
}

/* Gather every coefficient whose bucket is >= cut[t] (the candidates for the tau largest) into
 * slots claimed with an atomic counter per tensor; the host orders them (by magnitude, then
 * index), so the claim order does not matter. Slots past cap[t] are counted, not written.
 */
__kernel void compact(__global const float *S, const int rows, const int chunk, const int VP_, const int V_,
                      __global const uint *cut, __global const int *cap, __global const long *base,
                      __global volatile int *fill, __global float *vals, __global int *idx)
{
    const int c = get_global_id(0), t = get_global_id(1);
    const uint ct = cut[t];
    const int r1 = (c + 1) * chunk < rows ? (c + 1) * chunk : rows;
    for (int r = c * chunk; r < r1; ++r) {
        __global const float *s = S + ((long)t * rows + r) * VP_;
        for (int v = 0; v < V_; ++v) {
            const float x = s[v];
            if ((as_uint(fabs(x)) >> SHIFT) >= ct) {
                const int slot = atomic_inc(&fill[t]);
                if (slot < cap[t]) { vals[base[t] + slot] = x; idx[base[t] + slot] = r * VP_ + v; }
            }
        }
    }
}
