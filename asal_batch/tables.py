"""Plain-text tables shared by the study report, the vision validation report and the summary."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

def markdown_table(df: pd.DataFrame, digits: dict[str, int | str] | None = None, default_digits: int = 3) -> str:
    """A DataFrame as a GitHub-flavoured Markdown table.

    Args:
        df: The table (its index is not written; reset it first to keep it).
        digits: Per float column, its decimals (an int) or a format spec (``".4g"``).
        default_digits: Decimals of other float columns.

    Returns:
        The table's lines, or ``"(none)"`` for an empty table.
    """
    if len(df) == 0:
        return "(none)"
    digits = digits or {}

    def cell(col, v) -> str:
        if v is None:
            return "n/a"
        if isinstance(v, (bool, np.bool_)):
            return "yes" if v else "no"
        if isinstance(v, (float, np.floating)):
            if not math.isfinite(v):
                return "n/a"
            spec = digits.get(col, default_digits)
            return format(v, spec if isinstance(spec, str) else f".{spec}f")
        return str(v).replace("|", "\\|").replace("\n", " ")

    head = "| " + " | ".join(str(c) for c in df.columns) + " |"
    rule = "|" + "|".join("---:" if pd.api.types.is_numeric_dtype(df[c]) else "---" for c in df.columns) + "|"
    body = ["| " + " | ".join(cell(c, v) for c, v in zip(df.columns, r)) + " |"
            for r in df.itertuples(index=False, name=None)]
    return "\n".join([head, rule, *body])

