"""The surgkit data model: one versioned HDF5 format, readers, and torch datasets."""
from surgkit.data.format import (  # noqa: F401
    FORMAT_VERSION,
    UNLABELLED,
    Annotations,
    Episode,
    ImageStream,
    SurgFile,
    open_file,
    write_file,
    FileWriter,
)
