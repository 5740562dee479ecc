"""CyberGlove ingest: formats (readers/writers), layouts, calibration, sensor->human24 mapping, annotations.

Pure computations on arrays/DataFrames; the CLI command lives in
``handpipe.pipeline.cmd_glove``.
"""
from .calibration import Calibration, GainOffsetCalibration, IdentityCalibration, MatrixCalibration, PointMapCalibration, load_calibration  # noqa: F401
from .formats import (  # noqa: F401
                          RawRecording,
                          detect_format,
                          read_delimited,
                          read_graspdb,
                          read_graspdb_annotations,
                          read_mat,
                          read_serial_capture,
                          write_delimited,
                          write_graspdb,
                          write_graspdb_annotations,
                          write_serial_capture,
)
from .ingest import IngestResult, auto_layout, ingest_recording  # noqa: F401
from .layouts import Layout, load_layout  # noqa: F401
from .mapping import SensorMapping, load_mapping  # noqa: F401
