/* Algorithm 1's sums on the device (OpenCLBackend.train_sums).
 *
 * For one projected tensor S_t and its kept coefficients c (value val[t, c]): G_j[a, l_j(c)] +=
 * val[t, c] * S_t[c with its mode-j index set to a], for every mode j, i.e. S_[j] S~_[j]^T. The
 * host decodes each coefficient's location once: col[j, t, c] = l_j(c) and off[j, t, c] = the
 * device offset of c with l_j set to 0, so the fibre through c along mode j is
 * S_t[off + a * stride_j] (strides n2 vp, vp, n1 n2 vp and 1 in the device layout (l3, p, v)).
 * One work-item per output row (a, j) of a tensor, so each row has one writer and sums in
 * coefficient order: deterministic. Tensor t of S is at t * tsize; G per tensor holds G1 (n1 x
 * n1), G2, G3 and G4 row-major, one after the other. The host weighs and adds them.
 */
__kernel void gram(
    __global const float *S, const long tsize, __global const int *col, __global const int *off,
    __global const float *val, const int tau, const int n1, const int n2, const int n3, const int n4, const int vp,
    __global float *G)
{
    const int r = get_global_id(0);  /* the row over all modes: 0 .. n1 + n2 + n3 + n4 - 1 */
    const int t = get_global_id(1);
    const int nt = get_global_size(1);
    const int dims[4] = {n1, n2, n3, n4};
    const long strides[4] = {(long)n2 * vp, vp, (long)n1 * n2 * vp, 1};
    int j = 0, a = r;
    long goff = 0;
    while (a >= dims[j]) {
        a -= dims[j];
        goff += (long)dims[j] * dims[j];
        ++j;
    }
    const int n = dims[j];
    const long gsize = (long)n1 * n1 + (long)n2 * n2 + (long)n3 * n3 + (long)n4 * n4;
    __global float *g = G + t * gsize + goff + (long)a * n;
    for (int q = 0; q < n; ++q) g[q] = 0.0f;
    __global const float *s = S + t * tsize + a * strides[j];
    const long first = ((long)j * nt + t) * tau;
    for (int c = 0; c < tau; ++c) g[col[first + c]] += val[(long)t * tau + c] * s[off[first + c]];
}
