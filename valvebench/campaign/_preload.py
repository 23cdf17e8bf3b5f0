"""Imported by the local pool's fork server as it starts: the bench's kernels loaded once.

Every worker the server forks inherits them, and starts its first task at once.
"""

from valvebench.campaign.execute import warm_once

warm_once()
