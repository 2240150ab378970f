/* Angular images from sparse coefficients: the seed's equation (1) per patch, in coefficient space,
 * all three channels in one launch. With few mixes (angular_patches: patches in the vector lanes)
 * straight to the caller's RGB; with more (angular_stacked: mixes in the lanes) to the channels
 * with the lanes innermost, which finish_lanes then filters and converts eight images at a time.
 *
 * The host gives, per channel, the mixed angular rows A[k, l3, d] = sum_i light_w[d, i]
 * U3[k, light[d, i], l3] and B[k, l4, d] likewise from U4, (K, n, Dp): Dp = 8 * groups for
 * angular_stacked (zero lanes pad), the number of mixes D for angular_patches. Each coefficient
 * (value, and packed in `at` its spatial cell l1 * P2 + l2 in bits 0-7, angular indices l3 in
 * bits 8-19 and l4 in 20-31) of the patch's dictionary k adds value *
 * A[k, l3] * B[k, l4] to its cell of a P1 x P2 core; the image is then U1[k] core U2[k]^T (2 P^3
 * multiply-adds instead of P^2 per coefficient). The host orders each patch's coefficients by l4,
 * so successive adds mostly hit different cells and do not wait on each other. U1, U2 are
 * (K, P, P) row-major. Texel q of patch p, in a block `cols` patches wide, lands at row
 * p / cols * P1 + q / P2 - y0, column p % cols * P2 + q % P2 - x0 of dst (D, h, w, 3) where that
 * is inside the window: there M (Y, U, V), at least `floor`.
 */
#define CELL(t) ((t) & 0xff)
#define L3(t) ((t) >> 8 & 0xfff)
#define L4(t) ((t) >> 20)

/* One channel's arguments of the decode kernels. */
#define CHANNEL(c) \
    __global const float *U1_##c, __global const float *U2_##c, __global const float *A_##c, \
    __global const float *B_##c, __global const int *dic_##c, __global const int *start_##c, \
    __global const uint *at_##c, __global const float *val_##c
/* A shared angular base (see finish_images), added to each texel on its way to dst. */
#define BASE_PARAMS \
    const int nb, __global const int *bch, __global const float *ba, __global const float *bs
#define CHANNEL_ARGS(c) U1_##c, U2_##c, A_##c, B_##c, dic_##c, start_##c, at_##c, val_##c
#define CHANNEL_PARAMS \
    __global const float *U1, __global const float *U2, __global const float *A, __global const float *B, \
    __global const int *dic, __global const int *start, __global const uint *at, __global const float *val

/* out[i P2 + y] = sum_l a[i ai + l] b[y by + l bl] (i < P1, y < P2, l < L), per lane: each output
 * row summed in a fully unrolled row of registers (a loop over a private array's elements would
 * load and store every partial sum). */
static void rows_product(const float8 *a, const int ai, const int L, const float8 *b, const int by, const int bl,
                         float8 *out)
{
    for (int i = 0; i < P1; ++i) {
        float8 row[P2];
#pragma unroll
        for (int y = 0; y < P2; ++y) row[y] = (float8)(0.0f);
        for (int l = 0; l < L; ++l) {
            const float8 s = a[i * ai + l];
#pragma unroll
            for (int y = 0; y < P2; ++y) row[y] = s * b[y * by + l * bl] + row[y];
        }
#pragma unroll
        for (int y = 0; y < P2; ++y) out[i * P2 + y] = row[y];
    }
}

/* res = U1 core U2^T (2 P^3 multiply-adds) for 8 cores at once, in lanes of mixes or of patches:
 * v1 (P1 x P1), core (P1 x P2), v2 (P2 x P2), all row-major. */
static void core_product(const float8 *core, const float8 *v1, const float8 *v2, float8 *res)
{
    float8 part[P1 * P2];
    rows_product(core, P2, P2, v2, P2, 1, part); /* part[l1, y] = sum_l2 core[l1, l2] U2[y, l2] */
    rows_product(v1, P1, P1, part, 1, P2, res);  /* res[x, y] = sum_l1 U1[x, l1] part[l1, y] */
}

/* Where each of 8 lanes writes: lane j is patch p0 + j in image d, whose first texel is at row
 * y[j], column x[j] of the window (perhaps outside it) and would be at o[j] in dst (D, h, w, 3):
 * texel q at o[j] + (q / P2 * w + q % P2) * 3 where that is inside. Worked out once per
 * work-item, not per texel (a division each). True where all 8 lanes' patches lie wholly inside
 * the window (put_inside then writes them without a test). */
typedef struct {
    long o[8];
    int y[8], x[8], d;
} Lanes;

static bool lanes_at(Lanes *L, const int lanes, const int d, const int p0, const int cols, const int y0,
                     const int x0, const int h, const int w)
{
    L->d = d;
    bool inside = lanes == 8;
    for (int j = 0; j < lanes; ++j) {
        const int p = p0 + j;
        L->y[j] = p / cols * P1 - y0;  /* the patch's first texel in window coordinates */
        L->x[j] = p % cols * P2 - x0;
        L->o[j] = (((long)d * h + L->y[j]) * w + L->x[j]) * 3;
        inside = inside && L->y[j] >= 0 && L->y[j] + P1 <= h && L->x[j] >= 0 && L->x[j] + P2 <= w;
    }
    return inside;
}

/* Texel q of the 8 lanes, channels c0, c1, c2: in RGB (M times the channels and the base's nb
 * components, at least floor) to dst where it falls in the window (h x w). */
static void put(const float8 c0, const float8 c1, const float8 c2, const int q, const int lanes, const Lanes *L,
                const int h, const int w, BASE_PARAMS, __constant float *M, const float floor, __global float *dst)
{
    float rgb[3][8];
    vstore8(M[0] * c0 + M[1] * c1 + M[2] * c2, 0, rgb[0]);
    vstore8(M[3] * c0 + M[4] * c1 + M[5] * c2, 0, rgb[1]);
    vstore8(M[6] * c0 + M[7] * c1 + M[8] * c2, 0, rgb[2]);
    const int qy = q / P2, qx = q % P2;
    for (int j = 0; j < lanes; ++j) {
        const int y = L->y[j] + qy, x = L->x[j] + qx;
        if (y < 0 || y >= h || x < 0 || x >= w) continue;
        float r[3] = {rgb[0][j], rgb[1][j], rgb[2][j]};
        if (nb > 0) {
            float b[3] = {0.0f, 0.0f, 0.0f};
            __global const float *sp = bs + ((long)y * w + x) * nb, *an = ba + (long)L->d * nb;
            for (int k = 0; k < nb; ++k) b[bch[k]] += sp[k] * an[k];
            for (int c = 0; c < 3; ++c) r[c] += M[3 * c] * b[0] + M[3 * c + 1] * b[1] + M[3 * c + 2] * b[2];
        }
        __global float *o = dst + L->o[j] + (qy * w + qx) * 3;
        for (int c = 0; c < 3; ++c) o[c] = fmax(r[c], floor);
    }
}

/* put for 8 lanes whose patches lie wholly inside the window, all texels at once: no tests, each
 * lane's values stored from the vectors by name (s0 .. s7), the base's spatial weights gathered
 * likewise, the base and M in vectors. Measured for one 400 x 400 image against put: 0.5 ms less
 * plain, 1.5 ms less with a base. */
#define LANES(X) X(0) X(1) X(2) X(3) X(4) X(5) X(6) X(7)
static void put_inside(const float8 *c0, const float8 *c1, const float8 *c2, const Lanes *L, const int w,
                       BASE_PARAMS, __constant float *M, const float floor, __global float *dst)
{
#define AT(j) __global float *o##j = dst + L->o[j]; \
    __global const float *s##j = bs + ((long)L->y[j] * w + L->x[j]) * nb;
    LANES(AT)
    __global const float *an = ba + (long)L->d * nb;
    for (int q = 0; q < P1 * P2; ++q) {
        const int t = q / P2 * w + q % P2;
        float8 v0 = c0[q], v1 = c1[q], v2 = c2[q];
        for (int k = 0; k < nb; ++k) {
            const int i = t * nb + k, c = bch[k];
            const float8 add = an[k] * (float8)(s0[i], s1[i], s2[i], s3[i], s4[i], s5[i], s6[i], s7[i]);
            v0 += c == 0 ? add : (float8)(0.0f);
            v1 += c == 1 ? add : (float8)(0.0f);
            v2 += c == 2 ? add : (float8)(0.0f);
        }
        const float8 r = fmax(M[0] * v0 + M[1] * v1 + M[2] * v2, floor);
        const float8 g = fmax(M[3] * v0 + M[4] * v1 + M[5] * v2, floor);
        const float8 b = fmax(M[6] * v0 + M[7] * v1 + M[8] * v2, floor);
#define ST(j) o##j[3 * t] = r.s##j; o##j[3 * t + 1] = g.s##j; o##j[3 * t + 2] = b.s##j;
        LANES(ST)
    }
}

/* One channel of patch p for the 8 mixes 8g .. 8g + 7 (one float8 lane per mix) into res. */
static void mixes_channel(CHANNEL_PARAMS, const int n3, const int n4, const int dp, const int p, const int g,
                          float8 *res)
{
    const int k = dic[p];
    const int rg = dp / 8;  /* a row of A or B in float8s: mixes 8g .. 8g + 7 are its g-th */
    __global const float8 *a = (__global const float8 *)A + (long)k * n3 * rg + g;
    __global const float8 *b = (__global const float8 *)B + (long)k * n4 * rg + g;
    float8 core[P1 * P2];
    for (int q = 0; q < P1 * P2; ++q) core[q] = (float8)(0.0f);
    for (int c = start[p]; c < start[p + 1]; ++c) {
        const uint t = at[c];
        core[CELL(t)] = val[c] * a[L3(t) * rg] * b[L4(t) * rg] + core[CELL(t)];
    }
    float8 v1[P1 * P1], v2[P2 * P2];  /* this patch's U1 and U2 in every lane */
    for (int q = 0; q < P1 * P1; ++q) v1[q] = (float8)(U1[(long)k * P1 * P1 + q]);
    for (int q = 0; q < P2 * P2; ++q) v2[q] = (float8)(U2[(long)k * P2 * P2 + q]);
    core_product(core, v1, v2, res);
}

/* Work-item (p, g): patch p of the selection under mixes 8g .. 8g + 7, the channels as they are,
 * for finish_lanes: texel (y, x) of the window (h x w), channel c at float8 ((y w + x) 3 + c)
 * dp / 8 + g of dst (h, w, 3, dp), one vector store per texel and channel (padding lanes hold
 * zeros). Measured against writing each lane's RGB from here: faster, base and filter included. */
__kernel void angular_stacked(CHANNEL(0), CHANNEL(1), CHANNEL(2), const int n3, const int n4, const int dp,
                              const int cols, const int y0, const int x0, const int h, const int w,
                              __global float8 *dst)
{
    const int p = get_global_id(0), g = get_global_id(1), rg = dp / 8;
    float8 r0[P1 * P2], r1[P1 * P2], r2[P1 * P2];
    mixes_channel(CHANNEL_ARGS(0), n3, n4, dp, p, g, r0);
    mixes_channel(CHANNEL_ARGS(1), n3, n4, dp, p, g, r1);
    mixes_channel(CHANNEL_ARGS(2), n3, n4, dp, p, g, r2);
    const int py = p / cols * P1 - y0, px = p % cols * P2 - x0;
    for (int q = 0; q < P1 * P2; ++q) {
        const int y = py + q / P2, x = px + q % P2;
        if (y < 0 || y >= h || x < 0 || x >= w) continue;
        __global float8 *o = dst + ((long)y * w + x) * 3 * rg + g;
        o[0] = r0[q];
        o[rg] = r1[q];
        o[2 * rg] = r2[q];
    }
}

/* One channel of patches 8g .. 8g + 7 (one float8 lane per patch) under mix d into res. The
 * coefficient sums are scalar here, but the final U1 core U2^T runs on all 8 patches' cores at
 * once, each lane with its own dictionary's U1 and U2 (gathered into lanes first), where
 * `mixes_channel` would use one or two lanes of eight for one or two mixes. */
static void patches_channel(CHANNEL_PARAMS, const int n3, const int n4, const int dp, const int n, const int g,
                            const int d, float8 *res)
{
    const int lanes = min(8, n - 8 * g);
    /* lane j of element q at [8 q + j], read back as float8 rows */
    float core[8 * P1 * P2] __attribute__((aligned(32)));
    float u1[8 * P1 * P1] __attribute__((aligned(32))), u2[8 * P2 * P2] __attribute__((aligned(32)));
    for (int q = 0; q < 8 * P1 * P2; ++q) core[q] = 0.0f;
    for (int j = 0; j < 8; ++j) {
        const int p = 8 * g + min(j, lanes - 1), k = dic[p];  /* idle lanes repeat the last patch */
        for (int q = 0; q < P1 * P1; ++q) u1[8 * q + j] = U1[(long)k * P1 * P1 + q];
        for (int q = 0; q < P2 * P2; ++q) u2[8 * q + j] = U2[(long)k * P2 * P2 + q];
        if (j >= lanes) continue;
        __global const float *a = A + (long)k * n3 * dp + d;
        __global const float *b = B + (long)k * n4 * dp + d;
        for (int c = start[p]; c < start[p + 1]; ++c) {
            const uint t = at[c];
            core[8 * CELL(t) + j] += val[c] * a[L3(t) * dp] * b[L4(t) * dp];
        }
    }
    core_product((const float8 *)core, (const float8 *)u1, (const float8 *)u2, res);
}

/* Work-item (g, d): patches 8g .. 8g + 7 of the n under mix d, to RGB (for few mixes). */
__kernel void angular_patches(CHANNEL(0), CHANNEL(1), CHANNEL(2), const int n3, const int n4, const int dp,
                              const int n, const int cols, const int y0, const int x0, const int h, const int w,
                              BASE_PARAMS, __constant float *M, const float floor, __global float *dst)
{
    const int g = get_global_id(0), d = get_global_id(1);
    float8 r0[P1 * P2], r1[P1 * P2], r2[P1 * P2];
    patches_channel(CHANNEL_ARGS(0), n3, n4, dp, n, g, d, r0);
    patches_channel(CHANNEL_ARGS(1), n3, n4, dp, n, g, d, r1);
    patches_channel(CHANNEL_ARGS(2), n3, n4, dp, n, g, d, r2);
    const int lanes = min(8, n - 8 * g);
    Lanes L;
    if (lanes_at(&L, lanes, d, 8 * g, cols, y0, x0, h, w))
        put_inside(r0, r1, r2, &L, w, nb, bch, ba, bs, M, floor, dst);
    else
        for (int q = 0; q < P1 * P2; ++q) put(r0[q], r1[q], r2[q], q, lanes, &L, h, w, nb, bch, ba, bs, M, floor, dst);
}

/* The border filter, a crop and the shared angular base, then M and floor: the images' last steps
 * (sparsebtf.backends.Finish) on `src` (D, H, W, 3), the channels the kernels above decoded over
 * the window, into dst (D, h, w, 3), the crop from row cy, column cx of the window. Per window
 * row and column, `by`/`bx` hold the patch border whose filter moves it and `ty`/`tx` the tap:
 * k + 1 where it lies k texels before the border (it gains w[axis, c, k] times the jump), -(k + 1)
 * where it lies k texels from it on the far side (it loses as much), 0 where no border moves it;
 * depth <= P / 2, so one border at most per axis. Then channel bch[k] gains bs[y, x, k] ba[d, k]
 * for the nb components of the base. Work-item (y, d): row y of the crop in image d (a loop
 * over its texels: one work-item per texel costs the CPU device more than the texel's work). */
__kernel void finish_images(__global const float *src, const int H, const int W, const int cy, const int cx,
                            const int h, const int w, __global const int *by, __global const int *ty,
                            __global const int *bx, __global const int *tx, __constant float *wts, const int depth,
                            BASE_PARAMS, __constant float *M, const float floor, __global float *dst)
{
    const int y = get_global_id(0), d = get_global_id(1);
    if (y >= h) return;
    const int Y = y + cy, t0 = depth > 0 ? ty[Y] : 0;
    __global const float *img = src + (long)d * H * W * 3;
    __global const float *row = img + ((long)Y * W + cx) * 3;
    /* the row's jumps across the border row by[Y]: rows by[Y] and by[Y] - 1 (none: a zero weight) */
    __global const float *below = img + ((long)(t0 != 0 ? by[Y] : Y) * W + cx) * 3;
    __global const float *above = below - (t0 != 0 ? W * 3 : 0);
    const float sy = t0 > 0 ? 1.0f : -1.0f;
    const int ky = abs(t0) - 1;
    const float wy0 = t0 != 0 ? sy * wts[ky] : 0.0f, wy1 = t0 != 0 ? sy * wts[depth + ky] : 0.0f,
                wy2 = t0 != 0 ? sy * wts[2 * depth + ky] : 0.0f;
    __global const float *sp = bs + (long)y * w * nb, *an = ba + (long)d * nb;
    __global const int *txr = tx + cx, *bxr = bx + cx;
    __global float *o = dst + ((long)d * h + y) * w * 3;
    /* passes over the row in dst: the vertical jumps, the base, the horizontal jumps (the texels a
     * border column moves), then M and the floor; 10-15 % faster than one pass testing each texel */
    for (int x = 0; x < w; ++x) {
        const int i = 3 * x;
        o[i] = row[i] + wy0 * (below[i] - above[i]);
        o[i + 1] = row[i + 1] + wy1 * (below[i + 1] - above[i + 1]);
        o[i + 2] = row[i + 2] + wy2 * (below[i + 2] - above[i + 2]);
    }
    for (int k = 0; k < nb; ++k) {
        const float a = an[k];
        const int c = bch[k];
        for (int x = 0; x < w; ++x) o[3 * x + c] += sp[x * nb + k] * a;
    }
    if (depth > 0)
        for (int x = 0; x < w; ++x) {
            const int t1 = txr[x];
            if (t1 == 0) continue;
            const int i = 3 * x, b = 3 * (bxr[x] - cx), k = abs(t1) - 1;
            const float s = t1 > 0 ? 1.0f : -1.0f;
            o[i] += s * wts[3 * depth + k] * (row[b] - row[b - 3]);
            o[i + 1] += s * wts[4 * depth + k] * (row[b + 1] - row[b - 2]);
            o[i + 2] += s * wts[5 * depth + k] * (row[b + 2] - row[b - 1]);
        }
    for (int x = 0; x < w; ++x) {
        const int i = 3 * x;
        const float v0 = o[i], v1 = o[i + 1], v2 = o[i + 2];
        o[i] = fmax(M[0] * v0 + M[1] * v1 + M[2] * v2, floor);
        o[i + 1] = fmax(M[3] * v0 + M[4] * v1 + M[5] * v2, floor);
        o[i + 2] = fmax(M[6] * v0 + M[7] * v1 + M[8] * v2, floor);
    }
}

/* finish_images for the images in `angular_stacked`'s lanes: src (H, W, 3, dp), the base's
 * angular part transposed, bt (nb, dp), zero past the nd images. Work-item (y, g): row y of the
 * crop in images 8g .. 8g + 7, each step one texel of all eight (the filter's and the base's
 * weights shared by the lanes, loads and arithmetic in vectors). */
__kernel void finish_lanes(__global const float8 *src, const int H, const int W, const int cy, const int cx,
                           const int h, const int w, const int nd, const int dp, __global const int *by,
                           __global const int *ty, __global const int *bx, __global const int *tx,
                           __constant float *wts, const int depth, const int nb, __global const int *bch,
                           __global const float8 *bt, __global const float *bs, __constant float *M,
                           const float floor, __global float *dst)
{
    const int y = get_global_id(0), g = get_global_id(1), rg = dp / 8;
    if (y >= h) return;
    const int Y = y + cy, t0 = depth > 0 ? ty[Y] : 0, lanes = min(8, nd - 8 * g);
    __global const float8 *img = src + g, *row = img + (long)Y * W * 3 * rg;
    __global const float8 *below = img + (long)(t0 != 0 ? by[Y] : Y) * W * 3 * rg;
    __global const float8 *above = below - (t0 != 0 ? W * 3 * rg : 0);
    const float sy = t0 > 0 ? 1.0f : -1.0f;
    const int ky = abs(t0) - 1;
    const float wy0 = t0 != 0 ? sy * wts[ky] : 0.0f, wy1 = t0 != 0 ? sy * wts[depth + ky] : 0.0f,
                wy2 = t0 != 0 ? sy * wts[2 * depth + ky] : 0.0f;
    __global const float *sp = bs + (long)y * w * nb;
    for (int x = 0; x < w; ++x) {
        const int X = x + cx, i = 3 * X * rg;
        float8 v0 = row[i] + wy0 * (below[i] - above[i]);
        float8 v1 = row[i + rg] + wy1 * (below[i + rg] - above[i + rg]);
        float8 v2 = row[i + 2 * rg] + wy2 * (below[i + 2 * rg] - above[i + 2 * rg]);
        const int t1 = depth > 0 ? tx[X] : 0;
        if (t1 != 0) { /* the jump across the border column bx[X], in this row */
            const int b = 3 * bx[X] * rg, a = b - 3 * rg, k = abs(t1) - 1;
            const float s = t1 > 0 ? 1.0f : -1.0f;
            v0 += s * wts[3 * depth + k] * (row[b] - row[a]);
            v1 += s * wts[4 * depth + k] * (row[b + rg] - row[a + rg]);
            v2 += s * wts[5 * depth + k] * (row[b + 2 * rg] - row[a + 2 * rg]);
        }
        for (int k = 0; k < nb; ++k) {
            const float8 add = sp[x * nb + k] * bt[k * rg + g];
            const int c = bch[k];
            v0 += c == 0 ? add : (float8)(0.0f);
            v1 += c == 1 ? add : (float8)(0.0f);
            v2 += c == 2 ? add : (float8)(0.0f);
        }
        float rgb[3][8];
        vstore8(fmax(M[0] * v0 + M[1] * v1 + M[2] * v2, floor), 0, rgb[0]);
        vstore8(fmax(M[3] * v0 + M[4] * v1 + M[5] * v2, floor), 0, rgb[1]);
        vstore8(fmax(M[6] * v0 + M[7] * v1 + M[8] * v2, floor), 0, rgb[2]);
        for (int j = 0; j < lanes; ++j) {
            __global float *o = dst + (((long)(8 * g + j) * h + y) * w + x) * 3;
            o[0] = rgb[0][j];
            o[1] = rgb[1][j];
            o[2] = rgb[2][j];
        }
    }
}
