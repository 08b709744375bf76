"""Test set-up: the repository root on sys.path; torch on few threads; the ament index of
the venv that `make venv` installs the package into, unless the environment names one (the
Makefile exports it; pytest run directly gets it here)."""
import os
import sys
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
os.environ.setdefault("AMENT_PREFIX_PATH", str(REPO / ".venv"))
torch.set_num_threads(2)
