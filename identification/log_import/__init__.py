"""Importing logs from real machines into recorded digs (``exdyn import``).

One idea per module:

* :mod:`~identification.log_import.mapping`: the mapping file (TOML) and units;
* :mod:`~identification.log_import.readers`: MCAP, ROS 1/2 bags, HDF5 and CSV readers;
* :mod:`~identification.log_import.clock`: stamp checks, the sample clock, cutting;
* :mod:`~identification.log_import.angles`: joint angles from ram lengths and inclinations;
* :mod:`~identification.log_import.importer`: the pipeline from a log to digs, and writing them;
* the ``exdyn import`` verb is :mod:`exdyn_jax.cli.import_logs`.

The readers of MCAP, bags and HDF5 need the optional extra ``logs``
(``pip install 'exdyn-jax[logs]'``). See ``docs/importing-logs.md``.
"""

from identification.log_import.importer import (IMPORT_ERRORS, ImportedDig, ImportedLog, LogImportError, import_log,
                                                import_logs, write_imports)
from identification.log_import.mapping import LogMapping, MappingError, load_mapping

__all__ = ["IMPORT_ERRORS", "ImportedDig", "ImportedLog", "LogImportError", "LogMapping", "MappingError", "import_log",
           "import_logs", "load_mapping", "write_imports"]
