"""Experiments of Sec. VI: the driving job runner (:mod:`~sb3_uambrl.experiments.driving_jobs`) and
the reward-ranking check (:mod:`~sb3_uambrl.experiments.reward_ranking`)."""
