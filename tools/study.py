"""A PE study (``mvdepth-study``): see :mod:`mvdepth.eval.study_cli`.

python tools/study.py small_cpu --jobs 2 threads_per_run=1
"""

from mvdepth.eval.study_cli import main

if __name__ == "__main__":
    main()
