"""The modelling layer: formations, prediction models, cost terms, constraints, the problems built
from them and the capability declarations methods check them against. Nothing here solves
anything or imports a compiled kernel."""
