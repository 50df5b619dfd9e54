import sys
from pathlib import Path

# first: trajrobust holds numpy's and torch's CPU kernels to AVX2 before either loads (kernels.py),
# as the bench command does; a test module importing numpy first would otherwise key its runs apart
import trajrobust  # noqa: F401,E402

# test helpers (scenario_factory, ...) live beside the tests
sys.path.insert(0, str(Path(__file__).parent))
