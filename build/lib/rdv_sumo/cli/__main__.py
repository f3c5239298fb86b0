import sys

from rdv_sumo.cli.main import main

sys.exit(main())
