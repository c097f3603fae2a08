"""``python -m harness.campaign ...`` = ``companion campaign ...``."""

from harness.campaign.cli import main_campaign

raise SystemExit(main_campaign())
