"""``python -m hil.cli``: the `cartpole-hil` command."""
import os
import sys

from hil.cli.main import main
from hil.rig import signals

code = main()
if signals.received() is not None:
    # A signal ended the command, after its files were finished. Under ``python -m``, CPython (3.11, 3.12) then
    # ends the process with SIGINT itself (status -2, not 130) when the KeyboardInterrupt passed through code run
    # by exec() of a string (a dataclass or named tuple being made by a module imported late), even though it was
    # caught; the console script does not. So the status is given to the kernel directly.
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
sys.exit(code)
