import os
import sys

# Tests run on the CPU; keep XLA from grabbing every core for intra-op threads of tiny programs,
# and compile without LLVM's optimisations: the suite's programs are small and compile-bound, so
# this cuts it by a fifth (13:34 -> 10:52 on 2 cores); tests compare runs of one setting.
# XLA:CPU's newer fusion emitters take about twice as long as the classic ones to compile the
# suite's programs (a tiny IRL run: 69 s -> 37 s on a slow core, jaxlib 0.10.2); an unknown flag aborts XLA,
# so a jaxlib that lacks it (probed once per version, in a subprocess) runs without it.
os.environ.setdefault("JAX_PLATFORMS", "cpu")
BASE_FLAGS = "--xla_cpu_multi_thread_eigen=false --xla_backend_optimization_level=0"
CLASSIC_FUSION = "--xla_cpu_use_fusion_emitters=false"


def _xla_knows(flags: str) -> bool:
    import importlib.metadata
    import subprocess
    import tempfile
    import zlib
    try:
        version = importlib.metadata.version("jaxlib")
    except importlib.metadata.PackageNotFoundError:
        return False
    marker = os.path.join(tempfile.gettempdir(), f"imarl-jax-xla-flags-{version}-{zlib.crc32(flags.encode()):08x}")
    for answer in ("yes", "no"):
        if os.path.exists(f"{marker}.{answer}"):
            return answer == "yes"
    try:
        probe = subprocess.run([sys.executable, "-c", "import jax; jax.devices()"], capture_output=True,
                               check=False, env={**os.environ, "JAX_PLATFORMS": "cpu", "XLA_FLAGS": flags}, timeout=120)
    except subprocess.TimeoutExpired:
        return False  # not remembered: a busy machine is no answer
    answer = "yes" if probe.returncode == 0 else "no"
    open(f"{marker}.{answer}", "w").close()
    return answer == "yes"


if "XLA_FLAGS" not in os.environ:
    fast = f"{BASE_FLAGS} {CLASSIC_FUSION}"
    os.environ["XLA_FLAGS"] = fast if _xla_knows(fast) else BASE_FLAGS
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
