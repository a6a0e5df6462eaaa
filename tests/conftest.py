"""Suite-wide settings: the on-disk caches of the library point into a temporary directory,
so a test never reads what an earlier run (or the user) left there — and every process the
suite starts (SubprocVecEnv, Ray and Dask workers) inherits the same directory."""

import os
import tempfile

os.environ["SREACH_GYM_CACHE_DIR"] = tempfile.mkdtemp(prefix="sreach-gym-test-cache-")
