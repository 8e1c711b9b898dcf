import sys

from fastv2c.cli import main

sys.exit(main())
