"""The main job (``dbb_gym.main_job``; the installed package runs it as ``dbb-gym evaluate``).

    python agents/evaluate.py --out results --jobs 2
    python agents/evaluate.py --help   # every option
"""

import sys

from dbb_gym.main_job import main

if __name__ == "__main__":
    main(sys.argv[1:], prog="agents/evaluate.py")
