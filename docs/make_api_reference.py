"""Writes the API reference (docs/api/*.md) from the docstrings of every public name.

One page per package of ``torchrl_tmpo``; a public name is one listed in the package's
``__all__``. Each entry shows the signature and the full docstring (its ``Examples:`` run as
doctests in ``make test``). Regenerate after changing a public name:

    python docs/make_api_reference.py            # writes docs/api/
    python docs/make_api_reference.py --check    # exits 1 if docs/api/ is out of date
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import re
import sys
from pathlib import Path

PACKAGES = [
    "torchrl_tmpo",
    "torchrl_tmpo.objectives",
    "torchrl_tmpo.objectives.functional",
    "torchrl_tmpo.collectors",
    "torchrl_tmpo.modules",
    "torchrl_tmpo.envs",
    "torchrl_tmpo.rewards",
    "torchrl_tmpo.tasks",
    "torchrl_tmpo.data",
    "torchrl_tmpo.data.shared_step_grouping",
    "torchrl_tmpo.metrics",
    "torchrl_tmpo.trainers",
    "torchrl_tmpo.experiments",
    "torchrl_tmpo.experiments.strategy_coverage",
    "torchrl_tmpo.experiments.held_out_tasks",
    "torchrl_tmpo.experiments.t2i_digits",
    "torchrl_tmpo.checks",
    "torchrl_tmpo.toys",
]
OUT = Path(__file__).resolve().parent / "api"


_ADDRESS = re.compile(r" at 0x[0-9a-fA-F]+")


def _signature(obj) -> str:
    """The signature as text, without memory addresses (``<function f at 0x...>``) so pages are stable."""
    try:
        return _ADDRESS.sub("", str(inspect.signature(obj)))
    except (TypeError, ValueError):
        return ""


def _entry(name: str, obj) -> str:
    if inspect.ismodule(obj):  # its repr holds the install path: name it, and link its own page if any
        summary = (inspect.getdoc(obj) or "").split("\n")[0]
        return "\n".join([f"### `{name}`", "", f"module `{obj.__name__}`: {summary}", ""])
    if inspect.isclass(obj):
        kind, signature = "class", _signature(obj)
    elif callable(obj):
        kind, signature = "function", _signature(obj)
    else:
        kind, signature = "constant", f" = {obj!r}"[:200]
    doc = inspect.getdoc(obj) if (inspect.isclass(obj) or callable(obj)) else None
    lines = [f"### `{name}`", "", f"{kind} `{name}{signature}`", ""]
    if doc:
        lines += ["```text", doc, "```", ""]
    if inspect.isclass(obj):
        for member_name, member in sorted(vars(obj).items()):
            if member_name.startswith("_") or not callable(member) and not isinstance(member, property):
                continue
            member_doc = inspect.getdoc(member)
            if not member_doc:
                continue
            target = member.fget if isinstance(member, property) else member
            lines += [f"#### `{name}.{member_name}{_signature(target) if callable(target) else ''}`", "",
                      "```text", member_doc, "```", ""]
    return "\n".join(lines)


def render(package: str) -> str | None:
    try:
        module = importlib.import_module(package)
    except ImportError:
        return None
    names = getattr(module, "__all__", [])
    lines = [f"# `{package}`", "", inspect.getdoc(module) or "", ""]
    for name in names:
        lines.append(_entry(name, getattr(module, name)))
    return "\n".join(lines).rstrip() + "\n"


def pages() -> dict[str, str]:
    out = {}
    for package in PACKAGES:
        text = render(package)
        if text is not None:
            out[f"{package}.md"] = text
    index = ["# API reference", "", "Generated from the docstrings by `docs/make_api_reference.py`.", ""]
    index += [f"- [`{name[:-3]}`]({name})" for name in out]
    out["index.md"] = "\n".join(index) + "\n"
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if docs/api/ differs from the docstrings")
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args()
    expected = pages()
    if args.check:
        stale = [name for name, text in expected.items()
                 if not (args.out / name).is_file() or (args.out / name).read_text() != text]
        extra = [p.name for p in args.out.glob("*.md") if p.name not in expected] if args.out.is_dir() else []
        if stale or extra:
            print(f"docs/api is out of date: {stale + extra}; run python docs/make_api_reference.py")
            return 1
        return 0
    args.out.mkdir(parents=True, exist_ok=True)
    for stale in args.out.glob("*.md"):
        if stale.name not in expected:
            stale.unlink()
    for name, text in expected.items():
        (args.out / name).write_text(text)
    print(f"wrote {len(expected)} pages to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
