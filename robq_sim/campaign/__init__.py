"""Campaigns: a grid of seeded runs (scenarios x controllers x noise x seeds) on Dask.

- :mod:`~robq_sim.campaign.spec`: the grid and its options, from TOML (the built-in
  specs, ``paper``, are this package's data in ``specs/``);
- :mod:`~robq_sim.campaign.store`: the crash-safe Parquet part files of a campaign
  directory (``results.parquet/``, ``steps.parquet/``, ``campaign.json``);
- :mod:`~robq_sim.campaign.execute`: running the grid on Dask, skipping stored keys;
- :mod:`~robq_sim.campaign.throughput`: runs per second of a campaign;
- :mod:`~robq_sim.campaign.report`: ``report.md`` and its figures
  (:mod:`~robq_sim.campaign.report_figures`).
"""

from __future__ import annotations

from robq_sim.campaign.execute import run_campaign
from robq_sim.campaign.report import PAPER_COSTS, paired_ratio, write_report
from robq_sim.campaign.spec import CampaignSpec, builtin_specs, load_spec, parse_spec
from robq_sim.campaign.store import KEY_COLUMNS, RESULT_SCHEMA, compact, read_results, read_steps
from robq_sim.campaign.throughput import campaign_throughput

__all__ = [
    "KEY_COLUMNS",
    "PAPER_COSTS",
    "RESULT_SCHEMA",
    "CampaignSpec",
    "builtin_specs",
    "campaign_throughput",
    "compact",
    "load_spec",
    "paired_ratio",
    "parse_spec",
    "read_results",
    "read_steps",
    "run_campaign",
    "write_report",
]
