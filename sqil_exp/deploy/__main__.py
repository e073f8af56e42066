"""``python -m sqil_exp.deploy run_dir=<a finished run> [mode=learned|static_ptq] [bits=8] [key=value ...]``."""
import sys

from .run import main

if __name__ == "__main__":
    sys.exit(main())
