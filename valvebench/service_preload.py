"""Imported once by the fork server of `valvebench.service_processes`: the three services'
programs and their compiled kernels, loaded before any service is forked from it."""

import setproctitle  # noqa: F401 - set up here, where the process's arguments are its own

from services.cpu1_event import __main__ as _cpu1  # noqa: F401 - loaded to be inherited
from services.cpu1_event.core import warm_up as _warm_cpu1
from services.cpu2_fast import __main__ as _cpu2  # noqa: F401
from services.cpu2_fast.core import warm_up as _warm_cpu2
from services.plant_bench import __main__ as _plant  # noqa: F401
from services.plant_bench.core import warm_up as _warm_plant

for _warm in (_warm_plant, _warm_cpu2, _warm_cpu1):
    _warm()
