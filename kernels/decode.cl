/* Angular images from sparse coefficients: the seed's equation (1) per patch, in coefficient space.
 *
 * Work-item (p, g): patch p of the selection, for the 8 mixes 8g .. 8g + 7 at once (one float8
 * lane per mix). The host gives the mixed angular rows A[k, l3, d] = sum_i light_w[d, i]
 * U3[k, light[d, i], l3] and B[k, l4, d] likewise from U4, (K, n, Dp) with Dp = 8 * groups (zero
 * lanes pad). Each coefficient (value, spatial cell l1 * P2 + l2, angular indices l3, l4) of the
 * patch's dictionary k adds value * A[k, l3] * B[k, l4] to its cell of a P1 x P2 core; the image
 * is then U1[k] core U2[k]^T (2 P^3 multiply-adds instead of P^2 per coefficient). Successive
 * coefficients alternate between two partial cores, so two that hit the same cell do not wait on
 * each other's add. U1, U2 are (K, P, P) row-major; out is (D, n, P1, P2).
 */
/* Both decode kernels' arguments but the count (mixes or patches) before `base`. */
#define ANGULAR_PARAMS(COUNT) \
    __global const float *U1, __global const float *U2, \
    __global const float *A, const int n3, __global const float *B, const int n4, const int dp, \
    __global const int *dic, __global const int *start, \
    __global const int *cell, __global const int *l3, __global const int *l4, __global const float *val, \
    const int COUNT, const long base, const int cols, const int W, const long plane, __global float *out

/* res[x P2 + y] = sum_l1 v1[x P1 + l1] sum_l2 (c0 + c1)[l1 P2 + l2] v2[y P2 + l2], per lane: U1 core
 * U2^T (2 P^3 multiply-adds) for 8 cores at once, in lanes of mixes or of patches. */
static void core_product(const float8 *c0, const float8 *c1, const float8 *v1, const float8 *v2, float8 *res)
{
    float8 part[P1 * P2];  /* part[l1, y] = sum_l2 core[l1, l2] U2[y, l2] */
    for (int l1 = 0; l1 < P1; ++l1) {
        for (int y = 0; y < P2; ++y) part[l1 * P2 + y] = (float8)(0.0f);
        for (int l2 = 0; l2 < P2; ++l2) {
            const float8 s = c0[l1 * P2 + l2] + c1[l1 * P2 + l2];
            for (int y = 0; y < P2; ++y) part[l1 * P2 + y] = s * v2[y * P2 + l2] + part[l1 * P2 + y];
        }
    }
    for (int x = 0; x < P1; ++x)
        for (int y = 0; y < P2; ++y) {
            float8 s = (float8)(0.0f);
            for (int l1 = 0; l1 < P1; ++l1) s = v1[x * P1 + l1] * part[l1 * P2 + y] + s;
            res[x * P2 + y] = s;
        }
}

__kernel void angular(ANGULAR_PARAMS(nd))
{
    const int p = get_global_id(0), g = get_global_id(1), n = get_global_size(0);
    const int k = dic[p];
    const int rg = dp / 8;  /* a row of A or B in float8s: mixes 8g .. 8g + 7 are its g-th */
    __global const float8 *a = (__global const float8 *)A + (long)k * n3 * rg + g;
    __global const float8 *b = (__global const float8 *)B + (long)k * n4 * rg + g;
    float8 core0[P1 * P2], core1[P1 * P2];
    for (int q = 0; q < P1 * P2; ++q) core0[q] = core1[q] = (float8)(0.0f);
    int c = start[p];
    const int end = start[p + 1];
    for (; c + 1 < end; c += 2) {
        core0[cell[c]] = val[c] * a[l3[c] * rg] * b[l4[c] * rg] + core0[cell[c]];
        core1[cell[c + 1]] =
            val[c + 1] * a[l3[c + 1] * rg] * b[l4[c + 1] * rg] + core1[cell[c + 1]];
    }
    if (c < end) core0[cell[c]] = val[c] * a[l3[c] * rg] * b[l4[c] * rg] + core0[cell[c]];
    float8 v1[P1 * P1], v2[P2 * P2], res[P1 * P2];  /* this patch's U1 and U2 in every lane */
    for (int q = 0; q < P1 * P1; ++q) v1[q] = (float8)(U1[(long)k * P1 * P1 + q]);
    for (int q = 0; q < P2 * P2; ++q) v2[q] = (float8)(U2[(long)k * P2 * P2 + q]);
    core_product(core0, core1, v1, v2, res);
    const int lanes = min(8, nd - 8 * g);
    __global float *o = out + base + 8 * g * plane + (long)(p / cols) * P1 * W + p % cols * P2;
    for (int q = 0; q < P1 * P2; ++q) {
        float lane[8];
        vstore8(res[q], 0, lane);
        for (int d = 0; d < lanes; ++d) o[d * plane + q / P2 * W + q % P2] = lane[d];
    }
}

/* The same images for few mixes: work-item (g, d) decodes patches 8g .. 8g + 7 (one float8 lane
 * per patch) under mix d. The coefficient sums are scalar here, but the final U1 core U2^T runs
 * on all 8 patches' cores at once, each lane with its own dictionary's U1 and U2 (gathered into
 * lanes first), where `angular` would use one lane of eight for a single mix. */
__kernel void angular_patches(ANGULAR_PARAMS(n))
{
    const int g = get_global_id(0), d = get_global_id(1);
    const int lanes = min(8, n - 8 * g);
    /* lane j of element q at [8 q + j], read back as float8 rows */
    float core0[8 * P1 * P2] __attribute__((aligned(32))), core1[8 * P1 * P2] __attribute__((aligned(32)));
    float u1[8 * P1 * P1] __attribute__((aligned(32))), u2[8 * P2 * P2] __attribute__((aligned(32)));
    for (int q = 0; q < 8 * P1 * P2; ++q) core0[q] = core1[q] = 0.0f;
    for (int j = 0; j < 8; ++j) {
        const int p = 8 * g + min(j, lanes - 1), k = dic[p];  /* idle lanes repeat the last patch */
        for (int q = 0; q < P1 * P1; ++q) u1[8 * q + j] = U1[(long)k * P1 * P1 + q];
        for (int q = 0; q < P2 * P2; ++q) u2[8 * q + j] = U2[(long)k * P2 * P2 + q];
        if (j >= lanes) continue;
        __global const float *a = A + (long)k * n3 * dp + d;
        __global const float *b = B + (long)k * n4 * dp + d;
        int c = start[p];
        const int end = start[p + 1];
        for (; c + 1 < end; c += 2) {
            core0[8 * cell[c] + j] += val[c] * a[l3[c] * dp] * b[l4[c] * dp];
            core1[8 * cell[c + 1] + j] += val[c + 1] * a[l3[c + 1] * dp] * b[l4[c + 1] * dp];
        }
        if (c < end) core0[8 * cell[c] + j] += val[c] * a[l3[c] * dp] * b[l4[c] * dp];
    }
    float8 res[P1 * P2];
    core_product((const float8 *)core0, (const float8 *)core1, (const float8 *)u1, (const float8 *)u2, res);
    __global float *o[8];
    for (int j = 0; j < lanes; ++j)
        o[j] = out + base + d * plane + (long)((8 * g + j) / cols) * P1 * W + (8 * g + j) % cols * P2;
    for (int q = 0; q < P1 * P2; ++q) {
        float lane[8];
        vstore8(res[q], 0, lane);
        for (int j = 0; j < lanes; ++j) o[j][q / P2 * W + q % P2] = lane[j];
    }
}

/* Work-item (y, d): row y0 + y of image d, texels x0 .. x0 + w - 1, from the 3 channel planes
 * (each D x H x W) to dst (D, h, w, 3): each channel vector times the 3 x 3 matrix M, at least
 * `floor`. */
__kernel void mix_channels(
    __global const float *src, const long plane, const int W, const int y0, const int x0, const int w,
    __constant float *M, const float floor, __global float *dst)
{
    const int y = get_global_id(0), d = get_global_id(1), h = get_global_size(0), nd = get_global_size(1);
    __global const float *c0 = src + (long)d * plane + (long)(y0 + y) * W + x0;
    __global const float *c1 = c0 + nd * plane, *c2 = c1 + nd * plane;
    __global float *o = dst + ((long)d * h + y) * w * 3;
    for (int x = 0; x < w; ++x) {
        const float a = c0[x], b = c1[x], c = c2[x];
        o[3 * x] = fmax(M[0] * a + M[1] * b + M[2] * c, floor);
        o[3 * x + 1] = fmax(M[3] * a + M[4] * b + M[5] * c, floor);
        o[3 * x + 2] = fmax(M[6] * a + M[7] * b + M[8] * c, floor);
    }
}
