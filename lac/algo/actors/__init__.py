"""Actor families (Table 5): each a policy-extraction objective and an inference, on any critic.

A family sees the critic only through a function, ``q(obs, actions)``, the critic's scalar Q (an in-sample
family, IDQL, reads none: its critic ranks candidates at inference). Noise is an explicit input of ``act`` so
that training, export and the runtime agree.
"""

from __future__ import annotations

import dataclasses

from lac.algo.actors import cac, deterministic, fawac, fql, idql, rebrac
from lac.algo.actors.base import Family, Traits

FAMILY_CLASSES: dict[str, type[Family]] = {
    "deterministic": deterministic.DPG,
    "fql": fql.FQL,
    "fawac": fawac.FAWAC,
    "idql": idql.IDQL,
    "cac": cac.CAC,
    "rebrac": rebrac.ReBRAC,
}


def make_family(cfg, act_dim: int) -> Family:
    """The config's family (``cfg.family``), for actions of ``act_dim``."""
    return FAMILY_CLASSES[cfg.family](cfg, act_dim)


def traits_table(rows: list[tuple[str, Family]]) -> str:
    """Every family's `Traits` as one Markdown table, a row per ``(label, family)`` (docs/families.md holds the
    one ``python -m lac.cli.reference --families`` prints)."""
    names = [f.name for f in dataclasses.fields(Traits)]
    lines = ["| family | " + " | ".join(n.replace("_", " ") for n in names) + " |", "| --- |" + " --- |" * len(names)]
    for label, fam in rows:
        cells = [_cell(getattr(fam.traits, n)) for n in names]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _cell(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)
