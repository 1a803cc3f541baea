# Local processes through joblib: several dataset jobs side by side on one machine, e.g.
#   python scripts/generate.py -m hydra/launcher=local seed=0,1,2,3
# On one GPU, let the jobs share its memory: XLA_PYTHON_CLIENT_PREALLOCATE=false in the environment.
defaults:
  - joblib

n_jobs: 2
backend: loky
