import sys

from plant.emulator import main

sys.exit(main())
