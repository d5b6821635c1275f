"""Sweeps: a grid of methods x protocols x seeds, planned here and run by an engine
(in-process, Ray or Slurm through submitit). See ``python -m taco_bench.sweep --help``."""
