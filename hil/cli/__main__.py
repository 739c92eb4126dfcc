"""``python -m hil.cli``: the `cartpole-hil` command."""
import sys

from hil.cli.main import main

sys.exit(main())
