/* Algorithm 1's sums on the device (OpenCLBackend.train_sums).
 *
 * For one projected tensor S_t and its kept coefficients c (flat C-order location loc[t, c] over
 * (n1, n2, n3, n4), value val[t, c]): G_j[a, l_j(c)] += val[t, c] * S_t[c with its mode-j index set
 * to a], for every mode j, i.e. S_[j] S~_[j]^T. One work-item per output row (a, j) of a tensor, so
 * each row has one writer and sums in coefficient order: deterministic. S in the projection's
 * device layout (l3, p = l1 n2 + l2, v padded to vp), tensor t at t * tsize; G per tensor holds
 * G1 (n1 x n1), G2, G3 and G4 row-major, one after the other. The host weighs and adds them.
 */
__kernel void gram(
    __global const float *S, const long tsize, __global const long *loc, __global const float *val, const int tau,
    const int n1, const int n2, const int n3, const int n4, const int vp, __global float *G)
{
    const int r = get_global_id(0);  /* the row over all modes: 0 .. n1 + n2 + n3 + n4 - 1 */
    const int t = get_global_id(1);
    const int dims[4] = {n1, n2, n3, n4};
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
    __global const float *s = S + t * tsize;
    const long pv = (long)n1 * n2 * vp;
    for (int c = 0; c < tau; ++c) {
        long f = loc[(long)t * tau + c];
        int m[4];
        m[3] = f % n4;
        f /= n4;
        m[2] = f % n3;
        f /= n3;
        m[1] = f % n2;
        m[0] = f / n2;
        const int col = m[j];
        m[j] = a;
        g[col] += val[(long)t * tau + c] * s[m[2] * pv + (long)(m[0] * n2 + m[1]) * vp + m[3]];
    }
}
