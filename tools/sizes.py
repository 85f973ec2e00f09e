"""Files over 700 lines and functions over 80 lines in the non-test code (issue 24's limits).

    python tools/sizes.py            # every file and function over its limit, largest first
    python tools/sizes.py --check    # the same, exit status 1 when any is over

Python functions are measured by the AST (decorators to the last line, nested functions inside
their parent's count too); Rust functions from their `fn` line to the brace that closes them,
outside `#[cfg(test)]` modules. Test files (tests/, crates/*/tests, `mod tests`) are left out.
"""

from __future__ import annotations

import argparse
import ast
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
FILE_LIMIT, FN_LIMIT = 700, 80
FN_RE = re.compile(
    r"^\s*(pub(\([^)]*\))?\s+)?(const\s+)?(async\s+)?(unsafe\s+)?(extern\s+\"C\"\s+)?fn\s+(\w+)"
)


def python_functions(path: Path) -> list[tuple[str, int]]:
    tree = ast.parse(path.read_text())
    out: list[tuple[str, int]] = []

    def walk(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef):
                start = min([d.lineno for d in child.decorator_list] + [child.lineno])
                out.append((f"{prefix}{child.name}", (child.end_lineno or start) - start + 1))
                walk(child, f"{prefix}{child.name}.")
            elif isinstance(child, ast.ClassDef):
                walk(child, f"{prefix}{child.name}.")

    walk(tree, "")
    return out


def rust_functions(path: Path) -> list[tuple[str, int]]:
    lines = path.read_text().splitlines()
    out: list[tuple[str, int]] = []
    skip_until = -1
    for i, line in enumerate(lines):
        if i <= skip_until:
            continue
        if line.strip() == "#[cfg(test)]":
            skip_until = _block_end(lines, i + 1)
            continue
        m = FN_RE.match(line)
        if m is None:
            continue
        end = _block_end(lines, i)
        if end is not None and end > i:
            out.append((m.group(7), end - i + 1))
    return out


def _block_end(lines: list[str], start: int) -> int:
    """The line of the brace closing the first block opened at or after ``start`` (strings and
    comments are not parsed: good enough for rustfmt-formatted code)."""
    depth, opened = 0, False
    for j in range(start, len(lines)):
        code = lines[j].split("//", 1)[0]
        for ch in code:
            if ch == "{":
                depth, opened = depth + 1, True
            elif ch == "}":
                depth -= 1
                if opened and depth == 0:
                    return j
        if not opened and code.rstrip().endswith(";"):
            return j  # a declaration without a body
    return len(lines) - 1


def sources() -> list[Path]:
    py = sorted((ROOT / "python").rglob("*.py"))
    rs = [p for p in sorted((ROOT / "crates").rglob("*.rs")) if "/tests/" not in str(p)]
    return [p for p in py + rs if "/target/" not in str(p)]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--check", action="store_true", help="exit 1 when anything is over")
    args = ap.parse_args()
    files, fns = [], []
    for p in sources():
        rel = p.relative_to(ROOT)
        n = len(p.read_text().splitlines())
        if n > FILE_LIMIT:
            files.append((n, str(rel)))
        measured = python_functions(p) if p.suffix == ".py" else rust_functions(p)
        fns += [(k, f"{rel}:{name}") for name, k in measured if k > FN_LIMIT]
    for n, what in sorted(files, reverse=True):
        print(f"file {n:5} lines  {what}")
    for n, what in sorted(fns, reverse=True):
        print(f"fn   {n:5} lines  {what}")
    print(f"{len(files)} files over {FILE_LIMIT} lines, {len(fns)} functions over {FN_LIMIT} lines")
    return 1 if args.check and (files or fns) else 0


if __name__ == "__main__":
    sys.exit(main())
