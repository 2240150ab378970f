"""Every default of the method, written once: the CLI, the HTTP API, the pipeline and the
algorithms import them from here (:mod:`sparsebtf.spec` documents each)."""

from __future__ import annotations

#: The seed's SparseBTF(n) testing sparsities (tau_Y, tau_U, tau_V), storage-matched to n latents.
PRESETS: dict[int, tuple[int, int, int]] = {
    16: (308, 32, 32),
    32: (885, 64, 64),
    64: (2037, 128, 128),
    128: (4617, 256, 256),
    256: (9226, 512, 512),
}
PRESET = 32  # SparseBTF(32) when neither a preset nor tau is given
EPS = 1e-5  # per-element MSE target of Algorithm 2 (the original's)
ALLOCATE = (
    "global"  # coefficients shared out over the whole BTF: 5x lower MSE on fabric at the same storage (BENCHMARKS.md)
)
CODECS = ("sparsebtf", "pca", "auto")  # the ensemble codec, the per-channel truncated SVD, or the better of both
CODEC = "sparsebtf"
DOMAIN = "auto"  # encoding domain (sparsebtf.domain): chosen by a trial (sparsebtf.pipeline.choose_settings)
NORMALISE = "auto"  # per-angular-image normalisation: chosen by a trial (sparsebtf.pipeline.choose_settings)
TRIAL_PATCHES = 8  # patches the trial of auto settings encodes, per candidate
TRIAL_DICTIONARIES = 2  # dictionaries the trial trains (at most the job's K): it ranks settings, it ships nothing
#: ``pca = auto`` computes the PCA baseline (sigma) for a BTF of at most this many samples (its
#: float32 YUV at most 4 GiB): 100 x 100 texels at 151 x 151 directions took 33 s a baseline
#: there, beside a 7-minute compress (BENCHMARKS.md), when each of the report's two read the input
#: five times; they now share those five reads (sparsebtf.metrics.pca_baselines).
PCA_AUTO_SAMPLES = 2**32 // 12
DEBLOCK = "on"  # the fitted border filter (sparsebtf.deblock): measured in BENCHMARKS.md
PATCH = 10  # texels per patch side
BATCH = 4  # patches per encode batch (and checkpoint)
#: Dictionaries each patch is projected on exactly, the best ranked by a rank-SCREEN_RANK estimate
#: (sparsebtf.screen); 0: all K, Algorithm 2 as written. Off by default: screening trades a small,
#: measured risk of a worse dictionary for 1.3-2x faster encoding (BENCHMARKS.md).
SCREEN = 0
SCREEN_RANK = 6  # spatial rank of the screening's estimate: the exact choice on 100 % of Y patches (BENCHMARKS.md)
#: Components of the shared angular base (sparsebtf.angular_base) the coefficients are a residual
#: of, chosen over Y, U and V by energy: measured against none at equal storage (BENCHMARKS.md).
BASE = "auto"
BASE_CANDIDATES = (0, 1, 3)  # what base = auto compares
MAX_BASE = 64
DICTIONARIES = 8  # K
SAMPLES = 32  # training patches drawn
MAX_OUTER = 6  # annealing steps (beta doublings)
MAX_INNER = 2  # dictionary updates per annealing step
SEED = 0
STARTS = ("random", "hosvd")  # training starts: the seed's random orthonormal, or HOSVD of the data
START = "hosvd"  # measured: 31-70 % lower error than the random start for the same budget (BENCHMARKS.md)
