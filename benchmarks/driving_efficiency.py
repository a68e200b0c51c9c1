"""UA-MBRL vs SAC on scenario (a): the paper's headline (Fig. 5), as jobs of the driving runner.

The same command line as ``python -m sb3_uambrl.experiments.driving_jobs`` (see its docstring):

    python benchmarks/driving_efficiency.py run --algo sac uambrl_sac --seeds 1 2 3 --steps 20000
    python benchmarks/driving_efficiency.py summarize benchmarks/results/driving
"""

from sb3_uambrl.experiments.driving_jobs import main

if __name__ == "__main__":
    main()
