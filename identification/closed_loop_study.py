"""Moved to :mod:`experiments.identified_model_study`."""

import sys

if __name__ == "__main__":
    sys.exit("python -m identification.closed_loop_study is now: python -m experiments.identified_model_study")
