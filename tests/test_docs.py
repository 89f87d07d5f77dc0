"""The documentation kept true by the source: the protocol table against protocol.py, the README's
tour and architecture.md's rooms against the package's files, the README's set-up commands
against .ci/run, and the writing rules (no time of day, issue number or first person in the
reference pages; no issue number or date anywhere in the package's source, comments and
docstrings included)."""

from __future__ import annotations

import re
from pathlib import Path

from locomon_edge import protocol

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "locomon_edge"
DOCS = ROOT / "docs"
README = ROOT / "README.md"

DEMO_COMMAND = "python3 -m venv .venv && .venv/bin/pip install -e '.[dev]' && .venv/bin/locomon-edge demo"
TEST_COMMAND = "python3 -m venv .venv && .venv/bin/pip install -e '.[dev]' && .venv/bin/pytest -q"
README_MAX_LINES = 150

# A room being renamed or folded into another: its old name on disk counts as the new one, and
# either name in a table counts as the new one. An entry whose old name is gone does nothing.
MOVING: dict[str, str] = {}  # old room name -> new one while a rename is in progress

# pages that record history and may carry times of day and issue numbers
HISTORY_PAGES = ("changelog.md", "results/")
TIME_OF_DAY = re.compile(r"\b\d{1,2}:\d\d(?::\d\d)? ?UTC\b")
ISSUE = re.compile(r"(?i)(\S+\s+)?\bissues?\s*#?\d+")
# an upstream project's tracker is a reference, not this project's history
UPSTREAM = {"python-can", "numba", "numpy", "scipy", "cantools", "zenoh", "zenoh-python", "cpython", "llvmlite"}
FIRST_PERSON = re.compile(r"\bI\b(?!/O)|(?i:\b(?:we|our|ours|ourselves|me|my)\b)")
DATE = re.compile(r"\b20\d\d-[01]\d-[0-3]\d\b")

# Mentions in the package's source still to be fixed: (file under locomon_edge/, text, why kept).
# An entry that matches nothing fails, so the list only shrinks.
PENDING_MENTIONS: list[tuple[str, str, str]] = [
]


# --- helpers ------------------------------------------------------------------------------------

def table_after(text: str, heading: str) -> list[list[str]]:
    """The cells of the first markdown table under ``heading`` (header and separator dropped)."""
    lines = text.splitlines()
    start = next((i for i, line in enumerate(lines) if line.strip() == heading), None)
    assert start is not None, f"no heading {heading!r}"
    rows = []
    for line in lines[start + 1:]:
        if line.startswith("|"):
            rows.append([c.strip() for c in re.split(r"(?<!\\)\|", line.strip().strip("|"))])
        elif rows or line.startswith("#"):
            break
    assert len(rows) > 2, f"no table under {heading!r}"
    return rows[2:]


def code_spans(cell: str) -> list[str]:
    return re.findall(r"`([^`]+)`", cell)


def room_name(token: str) -> str:
    """``locomon_edge/frames/`` -> ``frames``; ``core.py`` -> ``core``."""
    name = token.removeprefix("locomon_edge/").rstrip("/")
    return MOVING.get(name.removesuffix(".py"), name.removesuffix(".py"))


def package_rooms(private: bool) -> set[str]:
    """The top-level modules and packages of locomon_edge (``_*`` ones only with ``private``)."""
    names = set()
    for p in PACKAGE.iterdir():
        if p.name.startswith("__") or p.name == "py.typed":
            continue
        if p.is_dir() and (p / "__init__.py").exists():
            names.add(p.name)
        elif p.suffix == ".py":
            names.add(p.stem)
    names = {MOVING.get(n, n) for n in names}
    return names if private else {n for n in names if not n.startswith("_")}


def linked_pages(cell: str, base: Path) -> list[Path]:
    return [base / target.split("#")[0] for target in re.findall(r"\]\(([^)]+)\)", cell)
            if not target.startswith(("http:", "https:", "#"))]


# --- the protocol table -------------------------------------------------------------------------

def key_constants() -> dict[str, str]:
    """protocol.py's key-suffix constants: its upper-case strings that are no kind and no prefix."""
    return {n: v for n, v in vars(protocol).items()
            if n.isupper() and isinstance(v, str) and not n.startswith(("KIND_", "PAYLOAD_"))
            and n != "DEFAULT_PREFIX"}


def test_protocol_table_and_protocol_py_name_the_same_keys():
    rows = table_after((DOCS / "protocol.md").read_text(), "## Keys")
    constants = key_constants()
    problems, documented = [], set()
    for cells in rows:
        spans = code_spans(cells[0])
        key, names = spans[0], spans[1:]
        if not names:
            problems.append(f"row {key!r} names no protocol constant")
        for name in names:
            value = getattr(protocol, name, None)
            if value is None:
                problems.append(f"row {key!r}: protocol.{name} does not exist")
            elif name.isupper():
                documented.add(name)
                if not (key == value or key.startswith((value + "/", value + "?"))):
                    problems.append(f"row {key!r}: protocol.{name} is {value!r}")
            elif not callable(value):
                problems.append(f"row {key!r}: protocol.{name} is not a function")
        kinds = [k for k in code_spans(cells[2]) if re.fullmatch(r"[a-z_]+", k)]
        payload_kinds = {v for n, v in vars(protocol).items() if n.startswith("PAYLOAD_")}
        problems += [f"row {key!r}: payload kind {k!r} is no PAYLOAD_ constant" for k in kinds
                     if k not in payload_kinds]
    problems += [f"protocol.{n} = {v!r} is not in docs/protocol.md's key table"
                 for n, v in sorted(constants.items()) if n not in documented]
    text = (DOCS / "protocol.md").read_text()
    problems += [f"protocol.{n} is not mentioned in docs/protocol.md" for n in vars(protocol)
                 if n.startswith("KIND_") and f"`{n}`" not in text]
    if f"default prefix `{protocol.DEFAULT_PREFIX}`" not in text:
        problems.append(f"docs/protocol.md does not give the default prefix {protocol.DEFAULT_PREFIX!r}")
    assert not problems, "docs/protocol.md and protocol.py disagree:\n  " + "\n  ".join(problems)


# --- rooms --------------------------------------------------------------------------------------

def test_readme_tour_lists_exactly_the_package_rooms():
    """Every public top-level module and package of locomon_edge is in the tour, every name there
    exists, and every page it links to exists. Private ``_*`` modules are process set-up, not rooms
    a newcomer visits (architecture.md lists them)."""
    rows = table_after(README.read_text(), "## A short tour")
    listed, problems = set(), []
    for cells in rows:
        spans = code_spans(cells[0])
        in_package = spans[0].startswith("locomon_edge/")
        for token in spans:
            if in_package:
                listed.add(room_name(token))
            elif not (ROOT / token.rstrip("/")).exists():
                problems.append(f"{token} does not exist at the top of the repository")
        problems += [f"{cells[0]}: links {p.relative_to(ROOT)}, which does not exist"
                     for p in linked_pages(cells[-1], ROOT) if not p.exists()]
    rooms = package_rooms(private=False)
    problems += [f"locomon_edge/{n} is not in the README's tour" for n in sorted(rooms - listed)]
    problems += [f"the README's tour lists {n}, which is not in locomon_edge/" for n in sorted(listed - rooms)]
    assert not problems, "README.md's tour is out of date:\n  " + "\n  ".join(problems)


def test_architecture_rooms_list_every_module_and_package():
    rows = table_after((DOCS / "architecture.md").read_text(), "## Rooms")
    listed, problems = set(), []
    for cells in rows:
        listed |= {room_name(t) for t in code_spans(cells[0])}
        problems += [f"{cells[0]}: links {p.name}, which does not exist"
                     for p in linked_pages(cells[-1], DOCS) if not p.exists()]
    rooms = package_rooms(private=True)
    problems += [f"locomon_edge/{n} is not in architecture.md's rooms" for n in sorted(rooms - listed)]
    problems += [f"architecture.md's rooms list {n}, which is not in locomon_edge/" for n in sorted(listed - rooms)]
    assert not problems, "docs/architecture.md's rooms are out of date:\n  " + "\n  ".join(problems)


# --- the README ---------------------------------------------------------------------------------

def ci_commands() -> list[str]:
    """The commands .ci/run runs, without its ``limit <seconds>`` wrapper."""
    out = []
    for line in (ROOT / ".ci" / "run").read_text().splitlines():
        line = line.strip()
        m = re.match(r"limit \d+ (.*)", line)
        if m:
            out.append(m.group(1))
    return out


def test_readme_is_short_and_keeps_the_two_set_up_commands():
    lines = README.read_text().splitlines()
    assert len(lines) <= README_MAX_LINES, f"README.md has {len(lines)} lines (at most {README_MAX_LINES})"
    stripped = [line.strip() for line in lines]
    for command in (DEMO_COMMAND, TEST_COMMAND):
        assert command in stripped, f"README.md lost the set-up command: {command}"
    # .ci/run runs the test command step by step (pip there with -q, which changes no outcome)
    ci = [c.replace(" install -q ", " install ") for c in ci_commands()]
    steps = TEST_COMMAND.split(" && ")
    missing = [s for s in steps if s not in ci]
    assert not missing, f".ci/run does not run the README's test command; missing steps: {missing}"
    at = [ci.index(s) for s in steps]
    assert at == sorted(at), f".ci/run runs the README's test steps out of order: {steps}"


# --- writing rules ------------------------------------------------------------------------------

def prose_lines(text: str):
    """(line number, line) of a markdown page outside code blocks, inline code removed."""
    fenced = False
    for i, line in enumerate(text.splitlines(), 1):
        if line.lstrip().startswith("```"):
            fenced = not fenced
            continue
        if fenced or line.startswith(("    ", "\t")):
            continue
        yield i, re.sub(r"`[^`]*`", "", line)


def issue_mentions(line: str) -> list[str]:
    return [m.group(0).strip() for m in ISSUE.finditer(line)
            if not (m.group(1) and m.group(1).strip().strip("([{'\"").lower() in UPSTREAM)]


def test_reference_pages_carry_no_time_issue_number_or_first_person():
    problems = []
    for page in sorted(DOCS.rglob("*.md")):
        rel = page.relative_to(DOCS).as_posix()
        if rel.startswith(HISTORY_PAGES):
            continue
        text = page.read_text()
        for i, line in enumerate(text.splitlines(), 1):
            problems += [f"docs/{rel}:{i}: time of day {m.group(0)!r}" for m in TIME_OF_DAY.finditer(line)]
            problems += [f"docs/{rel}:{i}: {m!r}" for m in issue_mentions(line)]
        for i, line in prose_lines(text):
            problems += [f"docs/{rel}:{i}: first person {m.group(0)!r}" for m in FIRST_PERSON.finditer(line)]
    assert not problems, ("history belongs in docs/changelog.md and the commit messages:\n  "
                          + "\n  ".join(problems))


def test_package_source_names_no_issue_number_or_date():
    """Comments and docstrings say what the code does and why, not which issue asked or when."""
    found = []
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE).as_posix()
        for i, line in enumerate(path.read_text().splitlines(), 1):
            found += [(rel, i, m) for m in issue_mentions(line)]
            found += [(rel, i, m.group(0)) for m in DATE.finditer(line)]
    problems, used = [], set()
    for rel, i, text in found:
        hit = [k for k, (f, t, _why) in enumerate(PENDING_MENTIONS) if f == rel and t.lower() in text.lower()]
        used.update(hit)
        if not hit:
            problems.append(f"locomon_edge/{rel}:{i}: {text!r}")
    problems += [f"PENDING_MENTIONS entry {f}: {t!r} matches nothing: remove it"
                 for k, (f, t, _why) in enumerate(PENDING_MENTIONS) if k not in used]
    assert not problems, "issue numbers or dates in the package's source:\n  " + "\n  ".join(problems)
