"""How much of each script in algos/ is algorithm and how much is infrastructure (issue 15's target: infra <= half).

    python benchmarks/script_lines.py                 # every script in algos/
    python benchmarks/script_lines.py path/to/ppo.py  # any other file, e.g. CleanRL's ppo.py for comparison
    python benchmarks/script_lines.py --show algos/dpo_mpe.py  # every line with its class, to check the rules

Each statement's lines (blank, comment-only and docstring lines left out) are put in one of three classes:
- options: the `Args` dataclass (CleanRL's `parse_args`), what a user sets on the command line;
- infrastructure: imports, the argument checks (`check_args`), and every statement that runs the run rather than the
  algorithm: the run lifecycle (`run.`, `Run(`), logging (`writer.`, `print(`, `wandb`, `SummaryWriter`), timing
  (`time.time()`, SPS), seeding, finite checks, videos, checkpoints and resume (the whole `if run.saved:` block);
- algorithm: everything else (the env factory, networks, rollout, GAE, loss, update, beta rule).
An `if` or `with` whose header is infrastructure counts as infrastructure whole; any other compound statement's
header counts as algorithm and its body is classified statement by statement.
"""

from __future__ import annotations

import ast
import io
import re
import sys
import tokenize
from pathlib import Path

INFRA = re.compile(
    r"\brun\.|\bRun\(|\bwriter\b|\bprint\(|\bwandb\b|SummaryWriter|time\.time\(\)|\bsps\b|\bSPS\b|_start\b|_seconds\b"
    r"|\bcheck_finite\(|\bvideo\b|\brandom\.seed|np\.random\.seed|torch\.manual_seed|torch\.backends|\bstateful\b"
    r"|\bsaved\b|\bcheckpoint|\bstart_iteration\b|\brun_name\b|\bnexts\b|\bfigures\b"
)
INFRA_FUNCTIONS = {"check_args", "parse_args_checks"}
OPTION_CLASSES = {"Args"}
OPTION_FUNCTIONS = {"parse_args"}


def code_lines(source: str) -> set[int]:
    """Line numbers holding code: not blank, not comment-only, not part of a docstring."""
    lines = set()
    for token in tokenize.generate_tokens(io.StringIO(source).readline):
        if token.type not in (tokenize.COMMENT, tokenize.NL, tokenize.NEWLINE, tokenize.INDENT, tokenize.DEDENT):
            lines.update(range(token.start[0], token.end[0] + 1))
    tree = ast.parse(source)
    for node in ast.walk(tree):  # docstrings: a string expression first in a module, class or function body
        if isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef) and node.body:
            first = node.body[0]
            if (
                isinstance(first, ast.Expr)
                and isinstance(first.value, ast.Constant)
                and isinstance(first.value.value, str)
            ):
                lines.difference_update(range(first.lineno, first.end_lineno + 1))
        if isinstance(node, ast.ClassDef):  # attribute docstrings (tyro's option help): strings after a field
            for statement in node.body[1:]:
                if isinstance(statement, ast.Expr) and isinstance(statement.value, ast.Constant):
                    lines.difference_update(range(statement.lineno, statement.end_lineno + 1))
    return lines


def classify(source: str, show: bool = False) -> dict[str, int]:
    counted = code_lines(source)
    text = source.splitlines()
    classes: dict[str, set[int]] = {"options": set(), "infrastructure": set(), "algorithm": set()}

    def span(node: ast.AST) -> set[int]:
        start = min([node.lineno] + [d.lineno for d in getattr(node, "decorator_list", [])])
        return set(range(start, node.end_lineno + 1)) & counted

    def header(node: ast.AST) -> str:
        body_start = node.body[0].lineno if getattr(node, "body", None) else node.end_lineno + 1
        return "\n".join(text[node.lineno - 1 : max(node.lineno, body_start - 1)])

    def visit(statements: list[ast.stmt]) -> None:
        for node in statements:
            if isinstance(node, ast.Import | ast.ImportFrom):
                classes["infrastructure"] |= span(node)
            elif isinstance(node, ast.ClassDef) and node.name in OPTION_CLASSES:
                classes["options"] |= span(node)
            elif isinstance(node, ast.FunctionDef) and node.name in OPTION_FUNCTIONS:
                classes["options"] |= span(node)
            elif isinstance(node, ast.FunctionDef) and node.name in INFRA_FUNCTIONS:
                classes["infrastructure"] |= span(node)
            elif hasattr(node, "body") and isinstance(node.body, list):
                if isinstance(node, ast.If | ast.With) and INFRA.search(header(node)):
                    classes["infrastructure"] |= span(node)
                    continue
                head = set(range(node.lineno, node.body[0].lineno)) & counted
                classes["algorithm"] |= head
                visit(node.body)
                for extra in ("orelse", "finalbody"):
                    visit(getattr(node, extra, []))
                for handler in getattr(node, "handlers", []):
                    visit(handler.body)
                if isinstance(node, ast.If) and node.orelse:  # the `else:` line itself
                    classes["algorithm"] |= set(range(node.body[-1].end_lineno + 1, node.orelse[0].lineno)) & counted
            else:
                name = "infrastructure" if INFRA.search(ast.get_source_segment(source, node) or "") else "algorithm"
                classes[name] |= span(node)

    visit(ast.parse(source).body)
    classes["infrastructure"] -= classes["options"]
    classes["algorithm"] -= classes["options"] | classes["infrastructure"]
    if show:  # each line with its class: o(ptions), i(nfrastructure), a(lgorithm), or blank when not counted
        for number, line in enumerate(text, start=1):
            mark = next((name[0] for name, lines in classes.items() if number in lines), " ")
            print(f"{mark} {number:4} {line}")
    return {name: len(lines) for name, lines in classes.items()} | {"total": len(text)}


def main(paths: list[str]) -> None:
    show = "--show" in paths  # print every line with its class first
    paths = [p for p in paths if p != "--show"]
    files = [Path(p) for p in paths] or sorted(Path(__file__).resolve().parent.parent.glob("algos/*.py"))
    print(f"{'script':34} {'lines':>6} {'options':>8} {'algorithm':>10} {'infra':>6} {'infra/algorithm':>16}")
    for path in files:
        counts = classify(path.read_text(), show)
        ratio = counts["infrastructure"] / max(counts["algorithm"], 1)
        print(
            f"{path.name:34} {counts['total']:>6} {counts['options']:>8} {counts['algorithm']:>10} "
            f"{counts['infrastructure']:>6} {ratio:>16.2f}"
        )


if __name__ == "__main__":
    main(sys.argv[1:])
