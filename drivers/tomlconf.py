"""Layered TOML configuration: defaults < file (with `extends`) < `--set key=value`.

Shared by the daemon and the emulator so both report a bad file the same way:
one message naming the key and what is allowed, and exit code 2.
"""

from __future__ import annotations

import tomllib
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from pydantic import ValidationError

EXIT_CONFIG_ERROR = 2


class ConfigError(ValueError):
    """A configuration problem a user can fix; the message names the key."""


def deep_merge(base: Mapping[str, Any], top: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in top.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = value
    return out


def load_toml(path: Path, _seen: tuple[Path, ...] = (), *, path_keys: Sequence[str] = ()) -> dict[str, Any]:
    """Read a TOML file, resolving `extends = "other.toml"` (relative to the file) first.

    `path_keys` (dotted, e.g. "telemetry.zenoh_config"): a relative value is made absolute against
    the directory of the file that sets it, before the layers merge, so an overlay elsewhere and
    the config it extends each keep their own relative paths.
    """
    path = path.resolve()
    if path in _seen:
        raise ConfigError(f"{path}: `extends` loops back to itself")
    data = _read(path)
    _absolute_paths(data, path.parent, path_keys)
    parent = data.pop("extends", None)
    if parent is None:
        return data
    if not isinstance(parent, str):
        raise ConfigError(f"{path}: extends must be a file name (string)")
    return deep_merge(load_toml(path.parent / parent, (*_seen, path), path_keys=path_keys), data)


def _absolute_paths(data: dict[str, Any], directory: Path, path_keys: Sequence[str]) -> None:
    for key in path_keys:
        *tables, last = key.split(".")
        node: Any = data
        for t in tables:
            node = node.get(t) if isinstance(node, dict) else None
        if isinstance(node, dict) and isinstance(node.get(last), str) and not Path(node[last]).is_absolute():
            node[last] = str(directory / node[last])


def extends_root(path: Path) -> Path:
    """The file at the end of `path`'s `extends` chain: where the chain's relative paths live.

    WHY: an overlay that extends a config from elsewhere (`mrm-hil calibrate --out /tmp/x.toml`)
    sets numbers; the files the config names (emulator truth, Zenoh config, URDF) stay where the
    config that named them is.
    """
    seen: set[Path] = set()
    path = path.resolve()
    while path not in seen:
        seen.add(path)
        parent = _read(path).get("extends")
        if not isinstance(parent, str):
            return path
        path = (path.parent / parent).resolve()
    raise ConfigError(f"{path}: `extends` loops back to itself")


def _read(path: Path) -> dict[str, Any]:
    """One file's own table, `extends` not followed; ConfigError says what is wrong with it."""
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"config file {path} not found") from None
    except IsADirectoryError:
        raise ConfigError(f"{path} is a directory, not a config file") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a text file (TOML is UTF-8 text)") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None


def parse_value(text: str) -> Any:
    """A --set value is a TOML literal (1, 0.5, true, "x", [1, 2]); bare words are strings."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_overrides(data: dict[str, Any], overrides: Iterable[str]) -> dict[str, Any]:
    """Apply `dotted.key=value` overrides; list elements by index (`modules.0.node=3`)."""
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--set {item!r}: expected dotted.key=value")
        parts = key.strip().split(".")
        node: Any = data
        for i, part in enumerate(parts[:-1]):
            where = ".".join(parts[: i + 1])
            node = _list_item(node, part, where) if isinstance(node, list) else node.setdefault(part, {})
            if not isinstance(node, dict | list):
                raise ConfigError(f"--set {key}: {where} is a value, not a table")
        last = parts[-1]
        if isinstance(node, list):
            _list_item(node, last, key)
            node[int(last)] = parse_value(raw.strip())
        else:
            node[last] = parse_value(raw.strip())
    return data


def _list_item(items: list[Any], part: str, where: str) -> Any:
    if not part.isdigit() or int(part) >= len(items):
        raise ConfigError(f"--set {where}: index must be 0..{len(items) - 1}")
    return items[int(part)]


def format_validation_error(
    exc: ValidationError, source: str, renamed: Mapping[str, str] | None = None
) -> str:
    """One line per problem: `key: what is wrong (got value)`; `renamed`: old key name → new."""
    lines = [f"invalid configuration ({source}):"]
    for err in exc.errors():
        key = ".".join(str(p) for p in err["loc"]) or "<root>"
        msg = err["msg"]
        last = str(err["loc"][-1]) if err["loc"] else ""
        if err["type"] == "extra_forbidden" and renamed and last in renamed:
            msg = f"renamed to {renamed[last]!r}"
        elif err["type"] == "extra_forbidden":
            msg = "unknown key (check the spelling; see config/mrm2.toml for the allowed keys)"
        got = err.get("input")
        got_txt = "" if err["type"] in ("extra_forbidden", "missing") else f" (got {got!r})"
        lines.append(f"  {key}: {msg}{got_txt}")
    return "\n".join(lines)
