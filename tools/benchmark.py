"""The benchmark suite (``mvdepth-benchmark``): see :mod:`mvdepth.bench.cli`.

python tools/benchmark.py --suites model --frames 1 2 4 8 16 24 32 64
"""

from mvdepth.bench.cli import main

if __name__ == "__main__":
    main()
