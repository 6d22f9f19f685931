"""The ``jaxflex`` command line: ``reproduce``, ``montecarlo``, ``tune``, ``animate``.

The top layer: it imports the library and ``jaxflex.plot``, and neither imports it.
:func:`main` is the console script's entry point; the argparse types are shared by
every subcommand (``tune``'s included).
"""

from ._main import STABILIZERS as STABILIZERS
from ._main import UsageError as UsageError
from ._main import cpu_devices as cpu_devices
from ._main import finite_float as finite_float
from ._main import host_port as host_port
from ._main import int_in_range as int_in_range
from ._main import main as main
from ._main import out_dir as out_dir
from ._main import seed as seed
