"""The namespace of the library's docstring examples (run as doctests by ``make test``):
``np``, a temporary folder ``tmp``, and a tiny synthetic material ``tiny`` (6 x 6 texels, 4
lights and views) with helpers that turn it into a working store or an archive (3 x 3 patches)."""

from __future__ import annotations

import faulthandler
import os
import sys
import threading

from tests.blas import ONE_BLAS_THREAD

# The suite and every process it starts run BLAS on one thread, as Dask's workers do (tests/blas.py).
if "numpy" in sys.modules and any(os.environ.get(k) != v for k, v in ONE_BLAS_THREAD.items()):
    settings = " ".join(f"{k}={v}" for k, v in ONE_BLAS_THREAD.items())
    raise RuntimeError(
        f"a pytest plugin imported numpy before the suite could set its BLAS threads: run {settings} pytest"
    )
os.environ.update(ONE_BLAS_THREAD)

import numpy as np  # noqa: E402
import pytest  # noqa: E402

#: A test still running after this long is stuck, not slow (the longest takes under a minute).
HANG_SECONDS = float(os.environ.get("SPARSEBTF_TEST_HANG_SECONDS", 600))


@pytest.fixture(autouse=True)
def _hang_guard(request):
    """Ends the run with every thread's stack when a test hangs, instead of a silent CI timeout."""

    def fire() -> None:
        request.config.pluginmanager.getplugin("capturemanager").suspend_global_capture(in_=True)
        print(f"\n{request.node.nodeid}: still running after {HANG_SECONDS:g} s", file=sys.stderr, flush=True)
        faulthandler.dump_traceback(sys.stderr)
        os._exit(70)

    timer = threading.Timer(HANG_SECONDS, fire)
    timer.daemon = True
    timer.start()
    yield
    timer.cancel()


@pytest.fixture(autouse=True)
def _doctest_examples(request, doctest_namespace, tmp_path_factory):
    from _pytest.doctest import DoctestItem

    if not isinstance(request.node, DoctestItem):
        return
    from sparsebtf.directions import ring_set
    from sparsebtf.synth import SynthSource

    tmp = tmp_path_factory.mktemp("doctest")
    tiny = SynthSource("fabric", 6, ring_set("tiny", [0, 40], [1, 3]), seed=1)

    def tiny_store():
        from sparsebtf.store import ingest

        return ingest(tiny, tmp / "store", 3)

    def tiny_archive(tau=(20, 4, 4)):
        from sparsebtf.compress import Params, compress
        from sparsebtf.ensemble import random_orthonormal

        rng = np.random.default_rng(0)
        ens = {c: random_orthonormal(rng, 2, (3, 3, 4, 4)) for c in "YUV"}
        with tiny_store() as st:
            return compress(st, tmp / "tiny.sbtf", ens, Params.make(tau=tau), None)[0]

    from sparsebtf.formats import write

    doctest_namespace.update(np=np, tmp=tmp, tiny=tiny, tiny_store=tiny_store, tiny_archive=tiny_archive, write=write)
