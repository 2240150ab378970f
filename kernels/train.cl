/* Algorithm 1's sums on the device (OpenCLBackend.train_sums).
 *
 * For one projected tensor S_t and its kept coefficients c (value val[t, c]): G_j[a, l_j(c)] +=
 * val[t, c] * S_t[c with its mode-j index set to a], for every mode j, i.e. S_[j] S~_[j]^T. The
 * host decodes each coefficient's location once: col[j, t, c] = l_j(c) and off[j, t, c] = the
 * device offset of c with l_j set to 0, so the fibre through c along mode j is
 * S_t[off + a * stride_j] (strides n2 vp, vp, n1 n2 vp and 1 in the device layout (l3, p, v)).
 * One work-item per tensor walks its coefficients in order and adds each one's four fibres into
 * G transposed (row l_j(c) of G_j^T, contiguous): each entry sums in coefficient order, so the
 * result is deterministic and the same as one work-item per row of G_j would give, and the
 * mode-4 fibre is read as one contiguous run instead of by 151 work-items an element each (35 %
 * faster on a 2-core AMD EPYC). Tensor t of S is at t * tsize; G per tensor holds G1^T (n1 x n1),
 * G2^T, G3^T and G4^T row-major, one after the other. The host transposes, weighs and adds them.
 */
__kernel void gram(
    __global const float *S, const long tsize, __global const int *col, __global const int *off,
    __global const float *val, const int tau, const int n1, const int n2, const int n3, const int n4, const int vp,
    __global float *G)
{
    const int t = get_global_id(0), nt = get_global_size(0);
    const int dims[4] = {n1, n2, n3, n4};
    const long strides[4] = {(long)n2 * vp, vp, (long)n1 * n2 * vp, 1};
    const long gsize = (long)n1 * n1 + (long)n2 * n2 + (long)n3 * n3 + (long)n4 * n4;
    __global float *g = G + t * gsize;
    for (long q = 0; q < gsize; ++q) g[q] = 0.0f;
    __global const float *st = S + t * tsize;
    for (int c = 0; c < tau; ++c) {
        const float v = val[(long)t * tau + c];
        long goff = 0;
        for (int j = 0; j < 4; ++j) {
            const int n = dims[j];
            const long at = ((long)j * nt + t) * tau + c;
            __global float *row = g + goff + (long)col[at] * n;
            __global const float *s = st + off[at];
            for (int a = 0; a < n; ++a) row[a] += v * s[a * strides[j]];
            goff += (long)n * n;
        }
    }
}
