"""One BLAS thread per process, as Dask's nanny gives each worker
(``distributed.nanny.pre-spawn-environ``). On some CPUs OpenBLAS's sums depend on its thread count
(on an AMD EPYC with OpenBLAS 0.3.31, even sgemm's), so processes whose archives are compared bit
for bit run with the same count. The variables act only when set before numpy is first imported."""

ONE_BLAS_THREAD = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
