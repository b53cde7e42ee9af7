import sys

from hobs.cli import main

sys.exit(main())
