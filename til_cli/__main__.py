import sys

from til_cli import main

sys.exit(main())
