"""A safetensors file that names its format in its header (plain Python, no pickle).

The package's own tensor files (a BC policy's weights, an MLP adapter) carry a ``format``
entry in the safetensors header metadata; :func:`read_tensor_file` reads such a file and
refuses one that is not safetensors or names another format, with the message both give.
"""

from pathlib import Path
from typing import Dict, Tuple, Type, Union

from safetensors import safe_open, SafetensorError
from safetensors.torch import load_file
import torch


def read_tensor_file(path: Union[str, Path], format_name: str, what: str,
                     error: Type[ValueError] = ValueError
                     ) -> Tuple[Dict[str, torch.Tensor], Dict[str, str]]:
    """Return (tensors by name, header metadata) of a safetensors file of ``format_name``.

    ``what`` names the expected file in the message, e.g. 'a bc policy'.

    Raises:
        ValueError: (or ``error``, a subclass) not a safetensors file ('<path>: not a
            safetensors file (...)'), or its ``format`` is not ``format_name`` ('<path>:
            not <what> (format <found>, expected <format_name>)').

    """
    try:
        with safe_open(str(path), framework='pt') as handle:
            metadata = handle.metadata() or {}
        tensors = load_file(str(path))
    except (SafetensorError, OSError) as cause:
        raise error(f'{path}: not a safetensors file ({cause})') from cause
    if metadata.get('format') != format_name:
        raise error(f'{path}: not {what} (format {metadata.get("format")!r}, expected '
                    f'{format_name!r})')
    return tensors, metadata
