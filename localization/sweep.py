"""``python -m localization.sweep``: the parameter sweep's command name (the issue's contract).

The sweep records sequences with the simulator and evaluates the localizers on them, so its code lives
in :mod:`envs.sweep`; this module is only the command name. It is the one module of ``localization/``
allowed to import the simulator (the import-wall test names it): a driver that makes frames, which no
localizer module imports.
"""

import sys

from envs.sweep import main

if __name__ == "__main__":
    sys.exit(main())
