"""The seed report's published Table 1 (data, not logic): shown beside a Pendulum-v1 report
with 10k stages, labelled as not comparable (docs/report.md, "The seed report's Table 1")."""

from __future__ import annotations

from typing import Any

# seed report Table 1, p.18 (per stage: SAC, REDQ, AQE, STQE). Their STQE column is shifted by
# 5000 steps and averages per-episode training returns; re-binned on true 10k stages it reads
# PUBLISHED_STQE_REBINNED. Mixed protocols: shown next to ours, never compared with it.
PUBLISHED_TABLE1: dict[str, tuple[float, float, float, float]] = {
    "0–10k": (-340.463989, -372.834221, -143.260604, -299.041745),
    "10–20k": (-161.146171, -162.229554, -162.155741, -149.517515),
    "20–30k": (-123.692911, -124.368817, -126.005075, -163.167204),
    "30–40k": (-139.469741, -142.745871, -139.251447, -143.188397),
    "40–50k": (-154.828377, -156.711426, -153.269955, -144.306953),
    "50–60k": (-169.512431, -173.689995, -166.713645, -146.166639),
    "60–70k": (-138.527682, -140.055365, -133.752042, -132.978786),
}
PUBLISHED_STQE_REBINNED = (-855.98, -145.23, -135.02, -173.94, -136.15, -149.30, -142.85)
PUBLISHED_LABEL = "published (seed report), not comparable: mixed protocols"


def published_table1(table: dict[str, Any], width: int) -> dict[str, Any] | None:
    """The published rows beside this report's STQE stage means (None unless the report has
    Pendulum-v1 and 10k stages)."""
    if width != 10_000 or "Pendulum-v1" not in table:
        return None
    ours = {r["label"]: r["cells"].get("stqe") for r in table["Pendulum-v1"]["stages"]}
    rows = []
    for (label, vals), rebinned in zip(
        PUBLISHED_TABLE1.items(), PUBLISHED_STQE_REBINNED, strict=True
    ):
        mine = ours.get(label)
        rows.append(
            {
                "stage": label,
                "sac": vals[0],
                "redq": vals[1],
                "aqe": vals[2],
                "stqe": vals[3],
                "stqe_rebinned": rebinned,
                "this_report_stqe": None if mine is None else mine["mean"],
                "this_report_stqe_n": None if mine is None else mine["n"],
            }
        )
    return {"label": PUBLISHED_LABEL, "provenance": "seed report Table 1, p.18", "rows": rows}
