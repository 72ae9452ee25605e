"""``lac report``'s Table-5 view: each actor family with its original critic and with the LAC critic."""

from __future__ import annotations

import re

from lac.report.sweep import SPREAD, env_task, seed_stats, separated, spread_text

# Table 5: each family's original-critic preset and its LAC-critic preset.
TABLE5_PAIRS = {
    "deterministic": ("td3bc", "lac-s"),
    "fql": ("fql", "fql+lac"),
    "fawac": ("fawac", "fawac+lac"),
    "idql": ("idql", "idql+lac"),
    "cac": ("cac", "cac+lac"),
    "rebrac": ("rebrac", "rebrac+lac"),
}
FAMILY_TITLE = {
    "deterministic": "TD3+BC (deterministic)",
    "fql": "FQL (distilled flow)",
    "fawac": "FAWAC (flow)",
    "idql": "IDQL (diffusion)",
    "cac": "CAC (consistency)",
    "rebrac": "ReBRAC (deterministic)",
}


def family_panel(row: dict) -> tuple[str, int]:
    """A run's learning-curve panel and its place: the families in the table's order, in each its own critic before
    the LAC critic; a preset in no pair gets a panel of its own after them."""
    for i, (fam, pair) in enumerate(TABLE5_PAIRS.items()):
        if row["preset"] in pair:
            return FAMILY_TITLE[fam], 2 * i + pair.index(row["preset"])
    return row["preset"], 2 * len(TABLE5_PAIRS)


def paired_families(rows: list[dict]) -> int:
    """How many families have runs on both their own critic and the LAC critic."""
    presets = {r["preset"] for r in rows}
    return sum(own in presets and lac in presets for own, lac in TABLE5_PAIRS.values())


def table5(rows: list[dict]) -> list[dict]:
    """Per task and family: the original critic's and the LAC critic's score (mean over finished seeds), the gain."""
    out = []
    for env, task in dict.fromkeys(env_task(r["env"]) for r in rows):
        for fam, (own, lac) in TABLE5_PAIRS.items():
            # a sweep's grid variants of a preset ("fql (alpha=3)") pair with the same variant of the other
            here = [r for r in rows if env_task(r["env"]) == (env, task) and r["preset"] in (own, lac)]
            for variant in dict.fromkeys(_variant(r) for r in here):
                entry = _pair(here, own, lac, variant)
                if entry is not None:
                    out.append({"environment": env, "task": task, "family": fam, "variant": variant, **entry})
    return out


def _variant(row: dict) -> str:
    """The overrides a run has beyond its preset: its method label without the preset ("" for none)."""
    return row.get("method", row["preset"])[len(row["preset"]) :].strip()


CONTROLLED = re.compile(r"^\(gamma=([0-9.eE+-]+)\)$")


def _controlled(here: list[dict], lac: str, variant: str) -> list[dict]:
    """The controlled variant: an own-critic run whose only override is gamma (``--gamma 0.995``) pairs with the
    "+lac" preset's default runs when those train at that gamma (Table 6's), so both columns share it."""
    m = CONTROLLED.match(variant)
    if not m:
        return []
    gamma = float(m.group(1))
    return [r for r in here if r["preset"] == lac and _variant(r) == "" and r.get("gamma") == gamma]


def _pair(here: list[dict], own: str, lac: str, variant: str) -> dict | None:
    """One Table-5 row: the variant's runs on the original critic and on the LAC critic, and the gain."""
    cells = {}
    controlled = False
    for side, preset in (("baseline", own), ("lac_critic", lac)):
        members = [r for r in here if r["preset"] == preset and _variant(r) == variant]
        if side == "lac_critic" and not members and (members := _controlled(here, lac, variant)):
            controlled = True
        done = [r for r in members if r["steps_done"] >= r["steps_planned"] and r["score"] is not None]
        returns = [r["return_mean"] for r in done if r.get("return_mean") is not None]
        cells[side] = {
            "preset": preset,
            **seed_stats([r["score"] for r in done]),
            "seeds": len(members),
            "started": sum(r.get("started", True) for r in members),
            "return_mean": seed_stats(returns)["mean"],
            "commands": [r["command"] for r in members],
        }
    if not (cells["baseline"]["seeds"] or cells["lac_critic"]["seeds"]):
        return None
    a, b = cells["baseline"]["mean"], cells["lac_critic"]["mean"]
    return {
        **cells,
        "controlled": controlled,
        "gain": None if a is None or b is None else b - a,
        "separated": separated(cells["baseline"], cells["lac_critic"]),
    }


def table5_markdown(rows: list[dict]) -> str:
    t = table5(rows)
    if not t:
        return ""

    def cell(c):
        if c["mean"] is None:
            if not c["seeds"]:
                return "not run"
            return f"— ({c['seeds']} run(s), none finished)" if c["started"] else f"not started ({c['seeds']} planned)"
        ret = "" if c["return_mean"] is None else f", return {c['return_mean']:.1f}"
        return f"{spread_text(c)} (n={c['n']}{ret})"

    out = [
        "Table 5 shape: each family with its original critic and with the LAC critic (same actor and "
        f"objective); success % (mean of the last three evaluations) as {SPREAD}, over finished seeds. A gain is "
        "in bold only where the seeds separate (every seed of one column above every seed of the other); "
        "elsewhere the seeds do not separate the two critics.",
        "",
        "| environment | task | method | baseline | + LAC critic | gain | seeds separate |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in t:
        if r["gain"] is None:
            gain, sep = "", ""
        else:
            gain = f"**{r['gain']:+.1f}**" if r["separated"] and r["gain"] > 0 else f"{r['gain']:+.1f}"
            one_seed = min(r["baseline"]["n"], r["lac_critic"]["n"]) < 2
            sep = "one seed on a side" if one_seed else "no"
            if not one_seed and r["separated"]:
                sep = "yes" if r["gain"] > 0 else "yes, the other way (its own critic higher)"
        variant = r["variant"]
        if r.get("controlled"):  # the own critic at the LAC column's gamma: the controlled comparison
            variant = f"(controlled: both at {variant.strip('()')})"
        method = FAMILY_TITLE[r["family"]] + (f" {variant}" if variant else "")
        out.append(
            f"| {r['environment']} | {r['task']} | {method} | {cell(r['baseline'])} | "
            f"{cell(r['lac_critic'])} | {gain} | {sep} |"
        )
    out += ["", "Reproduce:", ""]
    out += [f"    {c}" for r in t for side in ("baseline", "lac_critic") for c in r[side]["commands"]]
    return "\n".join(out) + "\n"
