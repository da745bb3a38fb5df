"""``python -m mission_service`` is the ``mission-service`` command."""

import sys

from mission_service.cli import main

sys.exit(main())
