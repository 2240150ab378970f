/* Batched row-major GEMM with register tiles: C[i] = A[i] (M x K) * B[i] (K x N).
 *
 * Operands start at element offsets oa, ob, oc; batch i addresses each as (i / INNER) * stride_outer + (i % INNER) * stride_inner, so
 * one launch covers "the same matrix for every slice" (strides 0) and the (patch, dictionary)
 * layout of the coefficient buffer alike. Each work-item computes a TM x TN tile held in
 * registers; plain a * b + c (PoCL 3.0 does not inline fma()). TM, TN come in through -D.
 */
#ifndef TM
#define TM 4
#endif
#ifndef TN
#define TN 8
#endif

__kernel void gemm(
    __global const float *A, __global const float *B, __global float *C,
    const long oa, const long ob, const long oc,
    const int M, const int N, const int K, const int inner,
    const long sa_o, const long sa_i, const long sb_o, const long sb_i, const long sc_o, const long sc_i)
{
    const int n0 = get_global_id(0) * TN;
    const int m0 = get_global_id(1) * TM;
    const int i = get_global_id(2);
    if (m0 >= M || n0 >= N) return;
    const int io = i / inner, ii = i % inner;
    __global const float *a = A + oa + io * sa_o + ii * sa_i;
    __global const float *b = B + ob + io * sb_o + ii * sb_i;
    __global float *c = C + oc + io * sc_o + ii * sc_i;
    float acc[TM][TN];
    for (int r = 0; r < TM; ++r)
        for (int s = 0; s < TN; ++s)
            acc[r][s] = 0.0f;
    const int mr = (M - m0) < TM ? (M - m0) : TM;
    const int nr = (N - n0) < TN ? (N - n0) : TN;
    if (mr == TM && nr == TN) {
        for (int k = 0; k < K; ++k) {
            float bv[TN];
            for (int s = 0; s < TN; ++s) bv[s] = b[(long)k * N + n0 + s];
            for (int r = 0; r < TM; ++r) {
                const float av = a[(long)(m0 + r) * K + k];
                for (int s = 0; s < TN; ++s) acc[r][s] = av * bv[s] + acc[r][s];
            }
        }
    } else {
        for (int k = 0; k < K; ++k)
            for (int r = 0; r < mr; ++r) {
                const float av = a[(long)(m0 + r) * K + k];
                for (int s = 0; s < nr; ++s) acc[r][s] = av * b[(long)k * N + n0 + s] + acc[r][s];
            }
    }
    for (int r = 0; r < mr; ++r)
        for (int s = 0; s < nr; ++s)
            c[(long)(m0 + r) * N + n0 + s] = acc[r][s];
}
