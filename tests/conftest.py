import os
import sys

# Tests run on the CPU; keep XLA from grabbing every core for intra-op threads of tiny programs,
# and compile without LLVM's optimisations: the suite's programs are small and compile-bound, so
# this cuts it by a fifth (13:34 -> 10:52 on 2 cores); tests compare runs of one setting.
os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false --xla_backend_optimization_level=0")
# Compilation dominates the suite: a persistent cache, empty at the start of each session, lets
# tests (and the CLI subprocesses they start) that build the same program compile it once.
# With pytest-xdist the workers of one run share it (same PYTEST_XDIST_TESTRUNUID).
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    import tempfile
    run_id = os.environ.get("PYTEST_XDIST_TESTRUNUID") or f"pid{os.getpid()}"
    os.environ["JAX_COMPILATION_CACHE_DIR"] = os.path.join(tempfile.gettempdir(), f"imarl-jax-test-cache-{run_id}")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)
