"""`python -m ltfed.cli ...` (e.g. under torchrun): the `ltfed` command."""

import sys

from ltfed.cli import main

sys.exit(main())
