"""A TOML file's text, read as the UTF-8 that TOML requires, with errors that name the file."""

from __future__ import annotations

from pathlib import Path

from robq_sim.errors import ConfigError

__all__ = ["read_toml_text"]


def read_toml_text(path: Path, what: str) -> str:
    """A TOML file's text, decoded as UTF-8 (TOML's encoding).

    Parameters
    ----------
    path : pathlib.Path
        The file.
    what : str
        What the file is, for the error ("scenario", "campaign spec", "--overlay").

    Returns
    -------
    str
        The decoded text.

    Raises
    ------
    ConfigError
        When the bytes are not UTF-8: the file, the byte, its offset and line.
    OSError
        When the file cannot be read (with the path).
    """
    data = path.read_bytes()
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data[: exc.start].count(b"\n") + 1
        raise ConfigError(f"{what} {str(path)!r}: expected UTF-8 text (TOML), found byte "
                          f"0x{data[exc.start]:02x} at offset {exc.start} (line {line})") from None
