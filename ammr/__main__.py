import sys

from ammr.tools.cli import main

sys.exit(main())
