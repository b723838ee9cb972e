import sys

from ildmpc.threads import single_threaded_blas

single_threaded_blas()  # before numpy is imported

from orchestrator.cli import main  # noqa: E402

sys.exit(main())
