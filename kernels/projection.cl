/* The mode products of the projection (and of reconstruction).
 *
 * CPU devices: `modes43` (modes 4 and 3 fused, register tiles) then `spatial` (modes 1 and 2).
 * GPU devices: `gemm_local` for modes 4 and 3, then `spatial`.
 *
 * Register tiles: a work-item keeps TM rows x (16 * TN) columns in TM * TN float16 accumulators.
 * TM and TN are build options chosen per device: the tile must fit the vector registers, or the
 * accumulators spill to the stack and the rate halves (AVX2's 16 ymm registers: 6 x 16; AVX-512's
 * 32 zmm registers: 8 x 32). Plain a * b + c and direct vector pointer access: pip's PoCL 3.0
 * does not inline fma() or vload16.
 */
#ifndef TM
#define TM 6
#endif
#ifndef TN
#define TN 1
#endif

/* Modes 4 and 3 of one slice X_s (N3 x N4 with row pitch ldx: a point's spatial cell s) in one
 * pass, C_s = A3 (X_s B4) for one 16 TN-column panel and each of nk dictionaries in turn (A3 and
 * B4 stacked, N3 x N3 and VP x VP each, from dictionary k0 on), so X_s is read from memory once
 * for all of them (1.2x faster than a launch per dictionary) and the intermediate X_s B4 never
 * leaves the work-group's local memory (N3 x 16 TN floats, L1-resident and reused by the next
 * work-group on the same thread), where two GEMM launches would write it to memory and read it
 * back (1.35 to 1.45x faster on the development machine's AVX-512 Xeon). X_s is at
 * X + ox + s * N3 * ldx; for the j-th dictionary, row l3 of C_s is column block (s % p) * VP of
 * C + oc + j * sc_k + (s / p) * sc_b + l3 * ldc. Launch (VP / 16 TN, slices) with local size
 * (1, 1) (one work-item per `t`) and `t` of N3 * TN float16.
 */
/* acc = rows r0 .. r0 + ROWS - 1 of A (n3 rows of pitch lda; rows past n3 re-read row r0) times
 * the kdim x COLS-vector matrix B (rows of VT vectors, bstride vectors apart): one register tile
 * of `modes43`. */
#define TILE_PRODUCT(VT, ROWS, COLS, acc, A, r0, n3, lda, B, bstride, kdim)                   \
    {                                                                                      \
        long off_[ROWS];                                                                   \
        _Pragma("unroll") for (int r_ = 0; r_ < ROWS; ++r_) {                              \
            off_[r_] = (long)((r0) + r_ < (n3) ? (r0) + r_ : (r0)) * (lda);                \
            _Pragma("unroll") for (int v_ = 0; v_ < COLS; ++v_) acc[r_][v_] = 0;           \
        }                                                                                  \
        for (int k_ = 0; k_ < (kdim); ++k_) {                                              \
            VT bv_[COLS];                                                                  \
            _Pragma("unroll") for (int v_ = 0; v_ < COLS; ++v_) bv_[v_] = (B)[k_ * (bstride) + v_]; \
            _Pragma("unroll") for (int r_ = 0; r_ < ROWS; ++r_) {                          \
                const float av_ = (A)[off_[r_] + k_];                                      \
                _Pragma("unroll") for (int v_ = 0; v_ < COLS; ++v_) acc[r_][v_] = av_ * bv_[v_] + acc[r_][v_]; \
            }                                                                              \
        }                                                                                  \
    }

/* One dictionary's C_s panel = A3 (X_s B4) in VT vectors, COLS of them a row, ROWS-row register
 * tiles; t (local) holds X_s B4, c is the panel's first column of C_s's row 0. */
#define PANEL(VT, ROWS, COLS, x, ldx, a3, b4, t, c, ldc, n3, n4, vp)                         \
    {                                                                                      \
        VT acc[ROWS][COLS];                                                                \
        for (int r0 = 0; r0 < (n3); r0 += ROWS) { /* t = X_s B4 */                         \
            TILE_PRODUCT(VT, ROWS, COLS, acc, x, r0, n3, ldx, b4, (vp) / (int)(sizeof(VT) / 4), n4) \
            _Pragma("unroll") for (int r = 0; r < ROWS; ++r)                               \
                if (r0 + r < (n3))                                                         \
                    _Pragma("unroll") for (int v = 0; v < COLS; ++v) t[(r0 + r) * COLS + v] = acc[r][v]; \
        }                                                                                  \
        for (int a0 = 0; a0 < (n3); a0 += ROWS) { /* C_s panel = A3 t */                   \
            TILE_PRODUCT(VT, ROWS, COLS, acc, a3, a0, n3, n3, t, COLS, n3)                 \
            _Pragma("unroll") for (int r = 0; r < ROWS; ++r)                               \
                if (a0 + r < (n3))                                                         \
                    _Pragma("unroll") for (int v = 0; v < COLS; ++v)                       \
                        ((__global VT *)((c) + (long)(a0 + r) * (ldc)))[v] = acc[r][v];    \
        }                                                                                  \
    }

/* Rows of the narrow tiles that `modes43` gives a last panel with at most 8 real columns (151
 * view directions: 7 of 16), in float8 vectors. Full-size modes43 on the 2-core AMD EPYC, paired
 * against 16-column tiles there (medians of 10-12): 8 rows 0.91-0.98x the time, 12 rows
 * 0.97-0.98x, 16 rows 1.03-1.08x (the accumulators spill). */
#ifndef TM8
#define TM8 8
#endif

__kernel void modes43(
    __global const float *X, __global const float *A3, __global const float *B4, __global float *C,
    const long ox, const int ldx, const long oc, const long sc_b, const int ldc, const int n3, const int n4,
    const int vp, const int p, const int k0, const int nk, const long sc_k, __local float16 *t)
{
    const int n0 = get_global_id(0) * (16 * TN);
    const int s = get_global_id(1);
    /* The last panel, where no more than 8 of its columns are real: float8 tiles over those 8
     * (the rest of the panel written as zeros, as zero columns of B4 would give), not 16 TN. */
    const bool narrow = n4 - n0 <= 8;
    __global const float *x = X + ox + (long)s * n3 * ldx;
    for (int d = 0; d < nk; ++d) {
        __global const float *a3 = A3 + (long)(k0 + d) * n3 * n3;
        __global const float *b4 = B4 + (long)(k0 + d) * vp * vp + n0;
        __global float *c = C + oc + d * sc_k + (long)(s / p) * sc_b + (long)(s % p) * vp + n0;
        if (narrow) {
            __local float8 *t8 = (__local float8 *)t;
            PANEL(float8, TM8, 1, x, ldx, a3, (__global const float8 *)b4, t8, c, ldc, n3, n4, vp)
            for (int r = 0; r < n3; ++r)
                for (int v = 8; v < 16 * TN; ++v) c[(long)r * ldc + v] = 0.0f;
        } else {
            PANEL(float16, TM, TN, x, ldx, a3, (__global const float16 *)b4, t, c, ldc, n3, n4, vp)
        }
    }
}

/* GPU-oriented GEMM C = A (M x K) * B (K x N), batched (batch i adds (i / inner) * s_o +
 * (i % inner) * s_i to each operand's offset), with classic local-memory tiles. A work-group of TS x TS work-items computes a TS x TS block of C, one
 * element each; local id 0 runs along the columns so global reads and writes coalesce. Any
 * M, N, K; launch with global size (N, M) rounded up to TS, times the batch, and local size
 * (TS, TS, 1). On pip's PoCL CPU device it is correct but slow (the barriers); GPUs are its target.
 */
#ifndef TS
#define TS 16
#endif
__kernel void gemm_local(
    __global const float *A, __global const float *B, __global float *C,
    const int M, const int N, const int K, const int lda, const int ldb, const int ldc, const int inner,
    const long sa_o, const long sa_i, const long sb_o, const long sb_i, const long sc_o, const long sc_i)
{
    __local float As[TS][TS + 1], Bs[TS][TS + 1];  /* +1: no bank conflicts on the column reads */
    const int tx = get_local_id(0), ty = get_local_id(1);
    const int n = get_group_id(0) * TS + tx, m = get_group_id(1) * TS + ty;
    const int i = get_global_id(2);
    const int io = i / inner, ii = i % inner;
    __global const float *a = A + io * sa_o + ii * sa_i;
    __global const float *b = B + io * sb_o + ii * sb_i;
    __global float *c = C + io * sc_o + ii * sc_i;
    float acc = 0.0f;
    for (int k0 = 0; k0 < K; k0 += TS) {
        As[ty][tx] = (m < M && k0 + tx < K) ? a[(long)m * lda + k0 + tx] : 0.0f;
        Bs[ty][tx] = (k0 + ty < K && n < N) ? b[(long)(k0 + ty) * ldb + n] : 0.0f;
        barrier(CLK_LOCAL_MEM_FENCE);
#pragma unroll
        for (int kk = 0; kk < TS; ++kk) acc = As[ty][kk] * Bs[kk][tx] + acc;
        barrier(CLK_LOCAL_MEM_FENCE);
    }
    if (m < M && n < N) c[(long)m * ldc + n] = acc;
}

/* The two spatial modes of a 10 x 10 patch (or any P1 x P2), applied directly:
 * Y[a, b', v] = sum_i sum_j A1[a, i] A2[b', j] X[i, j, v] for a 16-wide block of v.
 * X and Y hold (P1 * P2) rows of ldx floats per slice; slice s is at o + s_o * (s / inner) + s_i * (s % inner).
 * Y may be X (in place): a work-item reads all of its block before it writes any of it.
 * Two small products instead of one kron(U1, U2) product: 2 P^3 instead of P^4 multiply-adds.
 * AB (a divisor of P1 and P2, a build option) output rows share each loaded vector; AB = 5 made
 * the kernel 19 % faster than AB = 1 on PoCL's CPU device (acc[5] fits the 16 ymm registers).
 */
#ifndef AB
#define AB 1
#endif
__kernel void spatial(
    __global const float *X, __global float *Y, __constant float *A1, __constant float *A2,
    const int ldx, const int ldy, const int inner,
    const long sx_o, const long sx_i, const long ox, const long sy_o, const long sy_i, const long oy)
{
    const int v0 = get_global_id(0) * 16;
    const int s = get_global_id(1);
    __global const float *x = X + ox + (s / inner) * sx_o + (s % inner) * sx_i + v0;
    __global float *y = Y + oy + (s / inner) * sy_o + (s % inner) * sy_i + v0;
    float16 z[P1 * P2];
    /* AB output rows per pass share every loaded vector: AB multiply-adds per load, not one */
    for (int a0 = 0; a0 < P1; a0 += AB)
        for (int j = 0; j < P2; ++j) {
            float16 acc[AB];
#pragma unroll
            for (int q = 0; q < AB; ++q) acc[q] = 0;
            for (int i = 0; i < P1; ++i) {
                const float16 xv = ((__global const float16 *)(x + (long)(i * P2 + j) * ldx))[0];
#pragma unroll
                for (int q = 0; q < AB; ++q) acc[q] = A1[(a0 + q) * P1 + i] * xv + acc[q];
            }
#pragma unroll
            for (int q = 0; q < AB; ++q) z[(a0 + q) * P2 + j] = acc[q];
        }
    for (int a = 0; a < P1; ++a)
        for (int b0 = 0; b0 < P2; b0 += AB) {
            float16 acc[AB];
#pragma unroll
            for (int q = 0; q < AB; ++q) acc[q] = 0;
            for (int j = 0; j < P2; ++j) {
                const float16 zv = z[a * P2 + j];
#pragma unroll
                for (int q = 0; q < AB; ++q) acc[q] = A2[(b0 + q) * P2 + j] * zv + acc[q];
            }
#pragma unroll
            for (int q = 0; q < AB; ++q) ((__global float16 *)(y + (long)(a * P2 + b0 + q) * ldy))[0] = acc[q];
        }
}
