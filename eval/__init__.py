"""Evaluation, tables and figures: the leaderboard, the optimum's solves, the training reports (``python -m eval.X``).
"""

from __future__ import annotations

from pathlib import Path

_ROOT = Path(__file__).resolve().parents[1]


def project_path(name: str, root: Path = _ROOT) -> Path:
    """The project folder ``name`` (``results``, ``runs``): the checkout's when eval runs from one (a
    pyproject.toml beside the packages), else, installed, ``name`` in the working directory."""
    return root / name if (root / "pyproject.toml").is_file() else Path(name)
