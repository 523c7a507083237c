"""``python -m nr_reloc.cli`` (and ``torchrun ... -m nr_reloc.cli train MAP``): the ``nr-reloc`` command."""

import sys

from nr_reloc.cli import main

sys.exit(main())
