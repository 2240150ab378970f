/* Angular images from sparse coefficients: the seed's equation (1) per patch, in coefficient space.
 *
 * Work-item (p, d): patch p of the selection under mix d. Each coefficient (value, spatial cell
 * l1 * P2 + l2, angular indices l3, l4) of the patch's dictionary k adds value * a * b to its cell
 * of a P1 x P2 core, with a = sum_i lw[d, i] U3[k, light[d, i], l3] and b the same over U4 and the
 * view rows (weight-0 entries pad the mixes); the image is then U1[k] core U2[k]^T (2 P^3
 * multiply-adds instead of P^2 per coefficient). Factor matrices are (K, n, n) row-major.
 */
__kernel void angular(
    __global const float *U1, __global const float *U2, __global const float *U3, __global const float *U4,
    const int n3, const int n4,
    __global const int *dic, __global const int *start,
    __global const int *cell, __global const int *l3, __global const int *l4, __global const float *val,
    __global const int *light, __global const float *light_w, const int ml,
    __global const int *view, __global const float *view_w, const int mv,
    __global float *out)
{
    const int p = get_global_id(0), d = get_global_id(1), n = get_global_size(0);
    const int k = dic[p];
    __global const float *u3 = U3 + (long)k * n3 * n3;
    __global const float *u4 = U4 + (long)k * n4 * n4;
    float core[P1 * P2];
    for (int q = 0; q < P1 * P2; ++q) core[q] = 0.0f;
    for (int c = start[p]; c < start[p + 1]; ++c) {
        float a = 0.0f, b = 0.0f;
        for (int i = 0; i < ml; ++i) a = light_w[d * ml + i] * u3[(long)light[d * ml + i] * n3 + l3[c]] + a;
        for (int j = 0; j < mv; ++j) b = view_w[d * mv + j] * u4[(long)view[d * mv + j] * n4 + l4[c]] + b;
        core[cell[c]] += val[c] * a * b;
    }
    __global const float *u1 = U1 + (long)k * P1 * P1;
    __global const float *u2 = U2 + (long)k * P2 * P2;
    float part[P1 * P2];  /* part[l1, y] = sum_l2 core[l1, l2] U2[y, l2] */
    for (int l1 = 0; l1 < P1; ++l1)
        for (int y = 0; y < P2; ++y) {
            float s = 0.0f;
            for (int l2 = 0; l2 < P2; ++l2) s = core[l1 * P2 + l2] * u2[y * P2 + l2] + s;
            part[l1 * P2 + y] = s;
        }
    __global float *o = out + ((long)d * n + p) * (P1 * P2);
    for (int x = 0; x < P1; ++x)
        for (int y = 0; y < P2; ++y) {
            float s = 0.0f;
            for (int l1 = 0; l1 < P1; ++l1) s = u1[x * P1 + l1] * part[l1 * P2 + y] + s;
            o[x * P2 + y] = s;
        }
}
