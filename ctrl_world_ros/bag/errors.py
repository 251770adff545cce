"""Errors raised by the MCAP episode tools (``ctrl_world_ros.bag``)."""


class BagError(Exception):
    """Base class of every error raised by ``ctrl_world_ros.bag``."""


class InvalidTypeNameError(BagError, ValueError):
    """A ROS message type name is not of the form ``pkg/msg/Type`` (or ``pkg/Type``)."""


class MessageDefinitionNotFoundError(BagError, LookupError):
    """No ``.msg`` file of a message type (or of one of its dependencies) was found."""


class TopicError(BagError, KeyError):
    """A topic is unknown to the writer, or registered twice with different types."""

    def __str__(self) -> str:
        # KeyError quotes its argument; show the message as written.
        return str(self.args[0]) if self.args else ''


class EpisodeClosedError(BagError):
    """The episode writer was used after ``close()``."""


class NotAnEpisodeError(BagError):
    """A file is not an MCAP file of the ``ros2`` profile with ``ctrl_world_episode`` metadata."""


class IncompleteEpisodeError(BagError):
    """An MCAP file has no footer or summary (its writer was killed); see ``recover_episode``."""


class RecoveryError(BagError):
    """Nothing could be recovered from a damaged episode file."""
