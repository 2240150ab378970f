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
