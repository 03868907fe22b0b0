import sys

from physreg.cli import main

sys.exit(main())
