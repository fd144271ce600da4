"""
Exceptions of :mod:`fj_control.bag`; everything raised on purpose derives from :class:`BagError`.

Each message names the path, topic or type concerned and, where there is one, the fix.
"""

from __future__ import annotations


class BagError(Exception):
    """Root of every error this package raises on purpose."""


class MessageDefinitionNotFoundError(BagError):
    """No ``.msg`` file for a message type (or one of its dependencies) in the searched paths."""


class MessageDefinitionError(BagError):
    """A type name or a ``.msg`` file that cannot be understood."""


class BagExistsError(BagError):
    """The output bag directory already holds a bag."""


class UnknownTopicError(BagError):
    """A message for a topic that was never added with ``add_topic``."""


class BagWriteError(BagError):
    """A message or record that cannot be written (bad timestamp, closed writer, I/O error)."""


class EncodeError(BagWriteError):
    """A message object that cannot be CDR-encoded with its type's schema."""


class BagNotFoundError(BagError):
    """The bag path does not exist, or a bag directory holds no MCAP file."""


class NotMcapError(BagError):
    """The file is not an MCAP file (wrong magic bytes): a foreign file."""


class TruncatedBagError(BagError):
    """The MCAP file has no footer or no summary: the writer was killed; repair it."""


class UnknownSchemaEncodingError(BagError):
    """A channel whose schema or message encoding this package cannot decode."""


class DecodeError(BagError):
    """A message whose bytes do not decode with its channel's schema."""


class CorruptBagError(BagError):
    """An MCAP file whose structure is damaged beyond a missing summary."""


class RepairError(BagError):
    """A file that cannot be repaired (nothing recoverable, or an unusable destination)."""
