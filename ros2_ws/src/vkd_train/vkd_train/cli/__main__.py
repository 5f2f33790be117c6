"""``python -m vkd_train.cli ...`` is ``vkd ...``."""
import sys

from vkd_train.cli.main import main

sys.exit(main())
