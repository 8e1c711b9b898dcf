"""No function in fastv2c/ is longer than 60 lines (``end_lineno - lineno + 1``, decorators not counted,
the docstring counted): a longer one reads better as named steps. Reads the source with ast; imports nothing."""

from __future__ import annotations

import ast
from pathlib import Path

SOURCE = Path(__file__).resolve().parents[1] / "fastv2c"
MAX_LINES = 60

#: Functions still over the limit on this branch, each in a file another branch is rewriting now; the
#: lead empties this set once those branches are merged. (file under fastv2c/, qualified function name)
NOT_YET: set[tuple[str, str]] = set()


def function_lengths(root: Path = SOURCE) -> dict[tuple[str, str], int]:
    """``{(file relative to root, qualified name): lines}`` of every function and method under ``root``
    (nested ones as ``outer.inner``, methods as ``Class.method``)."""
    found = {}

    def visit(node: ast.AST, file: str, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                found[(file, prefix + child.name)] = child.end_lineno - child.lineno + 1
                visit(child, file, prefix + child.name + ".")
            elif isinstance(child, ast.ClassDef):
                visit(child, file, prefix + child.name + ".")
            else:
                visit(child, file, prefix)

    for path in sorted(root.rglob("*.py")):
        file = path.relative_to(root).as_posix()
        visit(ast.parse(path.read_text(encoding="utf-8"), filename=str(path)), file, "")
    return found


def test_no_function_is_over_60_lines():
    over = {key: n for key, n in function_lengths().items() if n > MAX_LINES and key not in NOT_YET}
    listed = "\n".join(f"fastv2c/{file}:{name}: {n} lines" for (file, name), n in sorted(over.items()))
    assert not over, f"functions over {MAX_LINES} lines (split them into named steps):\n{listed}"


def test_not_yet_lists_only_long_functions():
    """An entry that is short now, or gone, is taken out of NOT_YET, so the set only shrinks."""
    lengths = function_lengths()
    stale = sorted(key for key in NOT_YET if lengths.get(key, 0) <= MAX_LINES)
    assert not stale, f"no longer over {MAX_LINES} lines (or moved): remove from NOT_YET: {stale}"


def test_the_measure_counts_what_it_says(tmp_path):
    """Methods and nested functions are measured, by their own lines, docstring included."""
    body = "\n".join(f"    x{i} = {i}" for i in range(59))
    (tmp_path / "m.py").write_text(f'def short():\n{body}\n\n\nclass C:\n    def long(self):\n        """doc"""\n'
                                   + "\n".join(f"        y{i} = {i}" for i in range(60)) + "\n"
                                   + "        def inner():\n            return 1\n        return inner\n")
    got = function_lengths(tmp_path)
    assert got[("m.py", "short")] == 60
    assert got[("m.py", "C.long")] == 65 and got[("m.py", "C.long.inner")] == 2
