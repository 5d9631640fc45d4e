"""pytest: collect this package's doctests only where their optional dependency is installed."""

import importlib.util

collect_ignore = [] if importlib.util.find_spec("torch") else ["espnet.py", "espnetv2.py", "bench.py"]
