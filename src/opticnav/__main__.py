import sys

from opticnav.cli.main import main

sys.exit(main())
