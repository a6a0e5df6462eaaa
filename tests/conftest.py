"""Suite-wide settings: the on-disk caches of the library point into a temporary directory,
so a test never reads what an earlier run (or the user) left there — and every process the
suite starts (SubprocVecEnv, Ray and Dask workers) inherits the same directory."""

import os
import tempfile

os.environ["SREACH_GYM_CACHE_DIR"] = tempfile.mkdtemp(prefix="sreach-gym-test-cache-")


import pytest  # noqa: E402


@pytest.fixture(scope="module")
def ray_cluster():
    """A real local Ray instance (2 CPUs, no dashboard, 127.0.0.1 only) for one test module."""
    import ray

    assert not ray.is_initialized()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        assert ray.get_runtime_context().gcs_address.startswith("127.0.0.1:")
        yield ray
    finally:
        ray.shutdown()
