"""Puts ``tests/`` on ``sys.path`` so that test modules anywhere below can ``import media_server``."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
