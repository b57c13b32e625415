"""Shared pytest fixtures. Each area keeps its own tests in tests/<area>/."""

import os

# Two cores are shared by everything: keep torch and BLAS from oversubscribing them.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
