import sys

from daisyd.cli import main

sys.exit(main())
