#!/usr/bin/env python3
"""Thin wrapper: python python/scripts/rollout_libero.py --help (same as
python -m attnscope_recorder.libero.rollout)."""
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from attnscope_recorder.libero.rollout import main  # noqa: E402

sys.exit(main())
