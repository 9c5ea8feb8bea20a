"""Model-card metadata without what locates or identifies a machine: absolute paths, its user's home, its CPU.

Rule: every absolute path in a string (``/…``, ``~/…``, ``C:\\…``) becomes a relative name: the part below
``.cache/urbanlight/`` or ``$URBANLIGHT_HOME`` (``data/train_s10``, ``runs/s12-v2/model.pt``), else the part below
the repository (``model/weights/urbanlight-small.pt``), else the file name alone. API routes (``/v1/…``,
``/static/…``, ``/healthz``, ``/docs``) are not paths and stay. Top-level keys that name the machine
(:data:`MACHINE_KEYS`) are dropped; what a server answers also loses the running machine's host name and CPU model.
Used where a card is written (``python -m model.train export``, the SH add-on's card) and again where it is served
(``GET /v1/model``).
"""

from __future__ import annotations

import functools
import os
import re
import socket
from pathlib import Path

__all__ = ["MACHINE_KEYS", "relative_name", "redact_text", "redact_meta"]

MACHINE_KEYS = frozenset({"machine", "cpu", "cpu_model", "hostname", "host", "user", "username", "node"})
"""Top-level card keys that name the machine the weights were trained or exported on (dropped)."""
_API_ROOTS = frozenset({"v1", "static", "healthz", "docs", "openapi.json", "redoc"})
_REPO = Path(__file__).resolve().parents[1]
_SEP = r"[/\\]"
_PART = r"[^\s/\\\"'`,;()\[\]{}<>|*?]+"
_ABS_PATH = re.compile(rf"(?<![\w.~/\\:)\]}}-])(?:~|[A-Za-z]:)?{_SEP}{_PART}(?:{_SEP}(?:{_PART})?)+")
_HOME_ONLY = re.compile(r"^(?:~|/root|/home/[^/]+|/Users/[^/]+|[A-Za-z]:/Users/[^/]+)/?$")
_HOME_WORD = re.compile(r"(?<![\w.~/\\:)\]}-])/(?:root|home|Users)\b/?(?![\w/\\])")
"""An absolute path of two parts or more inside a string, not preceded by a word character or a closing bracket
(``km/s``, ``1/2`` and ``ln(1+16H)/ln(17)`` are not paths)."""


@functools.lru_cache(maxsize=1)
def _machine_words() -> tuple[str, ...]:
    """This machine's host name and CPU model name (removed from any string that holds them)."""
    words = []
    try:
        host = socket.gethostname()
        if len(host) >= 6:
            words.append(host)
    except OSError:
        pass
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                name = line.split(":", 1)[1].strip()
                if len(name) >= 6:
                    words.append(name)
                break
    except OSError:
        pass
    return tuple(words)


def _roots() -> list[str]:
    """Folders whose contents are named relative to them, most specific first."""
    roots = []
    home = os.environ.get("URBANLIGHT_HOME")
    if home:
        roots.append(home)
    roots.append(str(Path.home() / ".cache" / "urbanlight"))
    roots.append(str(_REPO))
    return [r.rstrip("/\\") + "/" for r in roots if r not in ("", "/")]


def relative_name(path: str) -> str:
    """The relative name of one absolute path (see the module's rule).

    Example:
        >>> relative_name("/home/ann/.cache/urbanlight/data/train_s10/.packed/x.npy")
        'data/train_s10/.packed/x.npy'
    """
    p = path.replace("\\", "/")
    if _HOME_ONLY.match(p):
        return "~"
    marker = ".cache/urbanlight/"
    if marker in p:
        return p.split(marker, 1)[1] or "."
    for root in _roots():
        if p.startswith(root):
            return p[len(root):] or "."
    return p.rstrip("/").rsplit("/", 1)[-1].lstrip("~") or "."


def _sub(m: re.Match) -> str:
    text = m.group(0)
    first = text.lstrip("~").lstrip("/\\").split("/", 1)[0].split("\\", 1)[0]
    if text.startswith("/") and first in _API_ROOTS:
        return text
    if not re.match(r"^(?:~|[A-Za-z]:)?[/\\]", text) or len(text) < 2:
        return text
    return relative_name(text)


def redact_text(text: str, this_machine: bool = False) -> str:
    """``text`` with every absolute path made relative; with ``this_machine``, the running machine's host name and
    CPU model are removed too (what a server answers; a card written to a file keeps the CPUs its figures were
    measured on)."""
    out = _HOME_WORD.sub("~", _ABS_PATH.sub(_sub, text))
    if this_machine:
        for w in _machine_words():
            out = out.replace(w, "(this machine)")
    return out


def redact_meta(obj, this_machine: bool = False, top: bool = True):
    """A copy of card metadata (nested dicts, lists, strings) redacted by the module's rule; ``top``: drop the
    :data:`MACHINE_KEYS` of the outermost dict."""
    if isinstance(obj, str):
        return redact_text(obj, this_machine)
    if isinstance(obj, dict):
        return {k: redact_meta(v, this_machine, False) for k, v in obj.items()
                if not (top and isinstance(k, str) and k.lower() in MACHINE_KEYS)}
    if isinstance(obj, (list, tuple)):
        return [redact_meta(v, this_machine, False) for v in obj]
    return obj
