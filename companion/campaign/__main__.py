"""``python -m companion.campaign ...`` = ``companion campaign ...``."""

from companion.campaign.cli import main_campaign

raise SystemExit(main_campaign())
