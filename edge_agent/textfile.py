"""The text files people write by hand or save from a spreadsheet: configs and CSVs.

They are UTF-8, possibly behind the byte-order mark spreadsheets put first. A file that is not
is bad input, and the message says which line holds the first byte that is not UTF-8, so
that it can be found and the file saved again as UTF-8.
"""

from __future__ import annotations

from pathlib import Path


class NotUtf8(ValueError):
    """The message names the file, the line and the byte."""


def read_text(path: Path) -> str:
    """The file's text; `NotUtf8` if it is not UTF-8 (`OSError` is the caller's)."""
    return decode(Path(path).read_bytes(), path)


def decode(data: bytes, path: Path | str) -> str:
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        undecoded = exc.object  # the bytes after the byte-order mark, if there was one
        line = undecoded.count(b"\n", 0, exc.start) + 1
        raise NotUtf8(f"{path} line {line}: not UTF-8 text (byte "
                      f"0x{undecoded[exc.start]:02X}); save the file as UTF-8") from None
