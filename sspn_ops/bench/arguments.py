"""Command-line argument types shared by ``sspn-ops bench`` and the scripts in benchmarks/."""

from __future__ import annotations

import argparse
from typing import Callable, Sequence


def csv_choices(choices: Sequence[str], what: str) -> Callable[[str], list[str]]:
    """An argparse type: a comma list of names from `choices` (in the order given).

    A name not in `choices` is an ``argparse.ArgumentTypeError`` that quotes it and lists the
    choices, so argparse prints one usage line instead of a traceback."""

    def parse(value: str) -> list[str]:
        items = [v.strip() for v in value.split(",") if v.strip()]
        bad = [v for v in items if v not in choices]
        if bad or not items:
            raise argparse.ArgumentTypeError(f"unknown {what} {bad or value!r}; choose from {', '.join(choices)}")
        return items

    return parse
