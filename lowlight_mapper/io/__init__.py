"""Recording readers and writers: every format becomes a :class:`~lowlight_mapper.io.base.Sequence`."""

from .base import Frame, Sequence  # noqa: F401
from .open import detect_format, open_sequence  # noqa: F401
from .write import WRITE_FORMATS, write_sequence  # noqa: F401
