"""The one exception type for bad user-supplied files.

Every reader of a file a user hands polysense (3DGS PLY, images, EXR, ``cameras.json`` / ``transforms.json``,
mesh sources, safetensors checkpoints, dataset folders) raises :class:`InputError` when the file is wrong: its
message starts with the file's path and says what is wrong with it. It is a ``ValueError``, so callers that
catch ``ValueError`` keep working.
"""

from __future__ import annotations


class InputError(ValueError):
    """A user-supplied file is missing a part, malformed or unsupported; the message names the file and the
    problem (``"<path>: <problem>"``)."""
