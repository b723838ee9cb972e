import sys

from fleetlink.signals import stop
from ildmpc.threads import single_threaded_blas

# The commands that run a fleet stop on SIGINT, SIGTERM and SIGHUP at any moment: from
# here, before the seconds of imports, a signal is a request they act on at their next wait.
if next((a for a in sys.argv[1:] if not a.startswith("-")), None) in ("launch", "resume"):
    stop.install()
single_threaded_blas()  # before numpy is imported

from orchestrator.cli import main  # noqa: E402

sys.exit(main())
