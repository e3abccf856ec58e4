"""What comes from outside is untrusted input: a LeRobot data set, a video or image folder or a
demo store someone sent you is shaped by whoever made it. Every importer and exporter checks
what it reads here, before it opens, allocates or writes anything from it:

- names that become paths or topics (cameras) are a safe character set: that check is the
  store's own (``clfd_data::is_safe_name``, on every manifest written or read);
- a path built from the input stays inside its root, after symbolic links are resolved;
- a path template is filled with a fixed set of integer or name fields, never evaluated
  (``str.format`` would read attributes and honour any width);
- only regular files are opened (a FIFO hangs the reader, a device never ends);
- numbers are finite and in range, images bounded in size before they are decoded.

Each refusal is one :class:`clfd.DataError` naming the file and what is wrong with it.
"""

from __future__ import annotations

import math
import os
import pathlib
import re
import stat
from collections.abc import Mapping
from typing import Any

from clfd import DataError

__all__ = [
    "MAX_IMAGE_PIXELS",
    "check_image_size",
    "fill_template",
    "inside",
    "number",
    "regular_file",
]

# The fields of a LeRobot path template: {name} or {name:0Nd} (N <= 9), nothing else.
_FIELD = re.compile(r"\{([a-z_]+)(?::(0[1-9]d|[1-9]d|d))?\}")

# 64 Mpixel: eight 4K frames, 200 MB decoded as RGB.
MAX_IMAGE_PIXELS = 1 << 26


def inside(root: pathlib.Path, relative: str, where: object) -> pathlib.Path:
    """``root / relative``, refused unless it resolves (symbolic links followed) inside
    ``root``: an absolute path or ``..`` in a data set's metadata must not read elsewhere."""
    base = root.resolve()
    path = (root / relative).resolve()
    if os.path.isabs(relative) or not path.is_relative_to(base):
        raise DataError(f"{where}: {relative[:200]!r} points outside {root}")
    return path


def fill_template(template: str, fields: Mapping[str, int | str], where: object) -> str:
    """``template`` with each ``{name}`` or ``{name:0Nd}`` replaced by ``fields[name]``; any
    other brace, field name or format is refused (the template is data, not code)."""
    if len(template) > 1000:
        raise DataError(f"{where}: a path template of {len(template)} characters")
    out, last = [], 0
    for match in _FIELD.finditer(template):
        out.append(template[last : match.start()])
        name, spec = match.group(1), match.group(2)
        if name not in fields:
            raise DataError(
                f"{where}: template field {{{name}}} is not one of {', '.join(sorted(fields))}"
            )
        value = fields[name]
        if spec:
            if not isinstance(value, int):
                raise DataError(f"{where}: template field {{{name}:{spec}}} needs an integer")
            out.append(format(value, spec))
        else:
            out.append(str(value))
        last = match.end()
    out.append(template[last:])
    if "{" in _FIELD.sub("", template) or "}" in _FIELD.sub("", template):
        raise DataError(
            f"{where}: template {template[:200]!r} has fields other than "
            f"{{name}} or {{name:0Nd}} of {', '.join(sorted(fields))}"
        )
    return "".join(out)


def regular_file(path: pathlib.Path) -> pathlib.Path:
    """``path`` if it is a regular file (after links); a FIFO, device or folder is refused
    before it is opened."""
    try:
        mode = path.stat().st_mode
    except FileNotFoundError:
        raise DataError(f"{path}: missing") from None
    except OSError as e:
        raise DataError(f"{path}: unreadable ({e.strerror})") from None
    if not stat.S_ISREG(mode):
        raise DataError(f"{path}: not a regular file")
    return path


def number(
    value: Any, what: str, where: object, *, low: float, high: float, integer: bool = False
) -> float | int:
    """``value`` if it is a finite number (an integer where ``integer``) in ``[low, high]``."""
    kinds = (int,) if integer else (int, float)
    if isinstance(value, bool) or not isinstance(value, kinds):
        kind = "an integer" if integer else "a number"
        raise DataError(f"{where}: {what} is {str(value)[:80]!r}, not {kind}")
    if not (math.isfinite(value) and low <= value <= high):
        raise DataError(f"{where}: {what} is {str(value)[:80]}, outside [{low:g}, {high:g}]")
    return value


def check_image_size(size: tuple[int, int], where: object) -> None:
    """Refuses an image whose header claims more than :data:`MAX_IMAGE_PIXELS`."""
    width, height = size
    if width * height > MAX_IMAGE_PIXELS:
        raise DataError(
            f"{where}: {width} x {height} pixels, more than the {MAX_IMAGE_PIXELS >> 20} "
            "Mpixel clfd decodes (no camera frame is that large)"
        )
