"""Monte Carlo landing campaigns on the lockstep SITL (``companion campaign``), scaled out on Dask.

Modules: :mod:`.envelope` (the TOML envelope, seeded draws), :mod:`.success` (the success
definition), :mod:`.run` (one landing; the Dask task; replay), :mod:`.engine` (Dask LocalCluster or
remote scheduler), :mod:`.stats` (confidence intervals, percentiles, paired comparison),
:mod:`.report` (CSV, summary, plots), :mod:`.cli` (``main_campaign``).
"""

from harness.campaign.cli import main_campaign
from harness.campaign.envelope import (
    Conditions,
    Envelope,
    code_changed_since,
    code_fingerprint,
    load_envelope,
    sample_conditions,
)
from harness.campaign.run import (
    LandingSpec,
    demo_options_for,
    execute_run,
    parse_campaign_run,
    replay_campaign_run,
)
from harness.campaign.success import Failure, SuccessCriteria, Verdict, evaluate_success

__all__ = ["Conditions", "Envelope", "code_changed_since", "code_fingerprint", "Failure", "LandingSpec", "SuccessCriteria", "Verdict",
           "demo_options_for", "evaluate_success", "execute_run", "load_envelope", "main_campaign",
           "parse_campaign_run", "replay_campaign_run", "sample_conditions"]
