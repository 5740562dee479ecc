import sys

from .cli import main

if __name__ == "__main__":   # not when a fork server or spawned worker imports the main module as __mp_main__
    sys.exit(main())
