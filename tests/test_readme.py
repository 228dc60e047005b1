"""The README stays true: its map is the package's tree, its curl examples answer what it shows, and
its "Documentation" list links every page of docs/.

The map ("## Map of the package", its code block) names, each on a line of its own indented under
its parent folder:

* every package of `service/`, at any depth (a folder with an `__init__.py`), and
* every module directly in `service/` (`service/*.py` but `__init__.py`).

Modules inside a package are not checked one by one: they are that package line's prose, and they
come and go with every change inside a package whose own docstring lists them. Every path the map
names must exist, also outside `service/` (`migrations/`, `bench/`, ...). A map line starts with
its name, a folder ending in `/` or a module in `.py`; a line of prose never does.

The examples: every `curl` command of the README's `sh` blocks runs, in the README's order, against
the app in process (TestClient, on each database), with the README's shell variables (`P=<id>`,
`J=$(curl ... | jq -r .id)`) bound to what the service really answered. An answer the README shows
(the `json` block right after the command's `sh` block, or the `#` comment lines right after the
command, optionally opened by `HTTP <status>, <content type>:`) must have the same keys at every
level, the same JSON types, lists of the same length, and the same values, except where a run
gives others: ids (the same UUID version) and timestamps (the same format), text the README
shortened with `...` (only its type), and what the sampled actions decide (`SAMPLED`: their
shape). A status the README states (`# 202 ...`, `HTTP 409`) must be the status; a command whose
answer the README does not state must succeed (2xx). Commands other than `curl` (`make`, `pgs`)
are not run.
"""

from __future__ import annotations

import json
import re
import shlex
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fastapi.testclient import TestClient

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def section(heading: str) -> str:
    """The text of the README's `## heading` section, up to the next `## ` heading."""
    return README.split(f"\n## {heading}\n", 1)[1].split("\n## ", 1)[0]


CODE_BLOCK = re.compile(r"^```(\w*)\n(.*?)^```\n", flags=re.MULTILINE | re.DOTALL)


# -- The map of the package --------------------------------------------------------------------------

MAP_NAME = re.compile(r"^( *)(\S+(?:/|\.py))(?: |$)")


def map_paths() -> set[str]:
    """Every path the map names, each joined to the folders it is indented under."""
    block = CODE_BLOCK.search(section("Map of the package"))
    assert block is not None, "the map of the package has no code block"
    parents: list[tuple[int, str]] = []  # (indent, path) of the folders the next line may be under
    paths = set()
    for line in block[2].splitlines():
        name = MAP_NAME.match(line)
        if name is None:
            continue  # a description continued from the line above
        indent = len(name[1])
        while parents and parents[-1][0] >= indent:
            parents.pop()
        path = (parents[-1][1] if parents else "") + name[2]
        paths.add(path)
        if path.endswith("/"):
            parents.append((indent, path))
    return paths


def service_tree() -> set[str]:
    """The packages of service/ (at any depth) and the modules directly in it, as the map spells them."""
    service = ROOT / "service"
    packages = {f"{init.parent.relative_to(ROOT).as_posix()}/" for init in service.rglob("__init__.py")}
    modules = {f"service/{module.name}" for module in service.glob("*.py") if module.name != "__init__.py"}
    return packages | modules


def test_the_map_names_every_package_of_service_and_every_module_directly_in_it() -> None:
    named = {path for path in map_paths() if path.startswith("service/")}
    tree = service_tree()
    assert not tree - named, f"README.md's map of the package does not name {sorted(tree - named)}"
    assert not named - tree, f"README.md's map of the package names what is not there: {sorted(named - tree)}"


def test_every_path_the_map_names_exists() -> None:
    paths = map_paths()
    assert {"service/", "migrations/", "tests/", "bench/", "docs/"} <= paths, sorted(paths)
    assert not [p for p in paths if not (ROOT / p).exists()], [p for p in paths if not (ROOT / p).exists()]


# -- The curl examples -----------------------------------------------------------------------------


@dataclass
class Curl:
    """One `curl` command of the README, and what the README says it answers."""

    command: str
    assign: tuple[str, str] | None = None  # `NAME=$(curl ... | jq -r .FIELD)`: (NAME, FIELD)
    status: int | None = None
    content_type: str | None = None
    answer: Any = None
    answer_text: list[str] = field(default_factory=list)


@dataclass
class Assign:
    """`NAME=value`: a shell variable set to a value an earlier answer of the README showed."""

    name: str
    value: str


@dataclass
class Loop:
    """`for i in $(seq N); do ... done`."""

    times: int
    body: str


Step = Curl | Assign | Loop

ASSIGN_CURL = re.compile(r"^(\w+)=\$\((curl .*) \| jq -r \.(\w+)\)$")
ASSIGN = re.compile(r"^(\w+)=(\S+)$")
LOOP_START = re.compile(r"^for \w+ in \$\(seq (\d+)\); do$")
STATUS_LINE = re.compile(r"^HTTP (\d{3})(?:, ([\w/+.-]+))?:\s*")
INLINE_STATUS = re.compile(r"^(\d{3})\b")


def split_comment(line: str) -> tuple[str, str]:
    """A shell line's command and its trailing `# comment` (a `#` outside quotes, after a blank)."""
    quote = ""
    for i, char in enumerate(line):
        if quote:
            quote = "" if char == quote else quote
        elif char in "'\"":
            quote = char
        elif char == "#" and (i == 0 or line[i - 1].isspace()):
            return line[:i].rstrip(), line[i + 1 :].strip()
    return line.rstrip(), ""


def parse_sh(block: str) -> list[Step]:
    lines = block.replace("\\\n", " ").splitlines()  # continued lines joined, as the shell does
    steps: list[Step] = []
    last: Curl | None = None  # the command whose comment lines may follow
    i = 0
    while i < len(lines):
        line = lines[i].strip()
        i += 1
        if line.startswith("#"):
            if last is not None:
                last.answer_text.append(line[1:])
            continue
        if last is not None and last.answer_text:
            last = None
        if not line:
            last = None
            continue
        if loop := LOOP_START.match(line):
            body = []
            while lines[i].strip() != "done":
                body.append(lines[i].strip())
                i += 1
            i += 1
            steps.append(Loop(int(loop[1]), "\n".join(body)))
            last = None
            continue
        command, comment = split_comment(line)
        if assigned := ASSIGN_CURL.match(command):
            last = Curl(assigned[2], assign=(assigned[1], assigned[3]))
        elif command.startswith("curl "):
            last = Curl(command)
        elif assigned := ASSIGN.match(command):
            steps.append(Assign(assigned[1], assigned[2]))
            last = None
            continue
        else:
            last = None  # `make`, `pgs`: not run
            continue
        if status := INLINE_STATUS.match(comment):
            last.status = int(status[1])
        steps.append(last)
    return steps


def readme_steps() -> list[Step]:
    """The steps of every `sh` block that runs curl, in order, each answer attached to its command."""
    steps: list[Step] = []
    blocks = list(CODE_BLOCK.finditer(README))
    for block, after in zip(blocks, [*blocks[1:], None], strict=True):
        if block[1] != "sh" or "curl " not in block[2]:
            continue
        block_steps = parse_sh(block[2])
        for step in block_steps:
            if isinstance(step, Curl) and step.answer_text:
                text = "\n".join(step.answer_text).strip()
                if status := STATUS_LINE.match(text):
                    step.status, step.content_type = int(status[1]), status[2]
                    text = text[status.end() :]
                step.answer = json.loads(text)
        if after is not None and after[1] == "json" and not README[block.end() : after.start()].strip():
            curls = [s for s in block_steps if isinstance(s, Curl)]
            curls[-1].answer = json.loads(after[2])
        steps += block_steps
    return steps


UUID_TEXT = re.compile(r"^[0-9a-f]{8}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{12}$")
TIMESTAMP = re.compile(r"^\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d(\.\d+)?(Z|[+-]\d\d:\d\d)$")


def text_format(text: str) -> str:
    if UUID_TEXT.match(text):
        return f"a version-{uuid.UUID(text).version} UUID"
    if TIMESTAMP.match(text):
        return "a timestamp " + ("in UTC (Z)" if text.endswith("Z") else "with an offset")
    return "text"


def json_type(value: Any) -> str:
    return {
        bool: "boolean",
        int: "integer",
        float: "number",
        str: "string",
        list: "list",
        dict: "object",
    }.get(type(value), "null")


SAMPLED = {"index", "label", "probabilities", "probability", "mean_reward"}
"""Keys whose values the sampled actions decide: their shape is compared, not their values."""


def differences(shown: Any, got: Any, where: str, ids: dict[str, str], exact: bool = True) -> list[str]:
    """How the answer `got` differs from the README's `shown`; records the ids shown in `ids`."""
    if json_type(shown) != json_type(got):
        return [f"{where}: the README shows {json_type(shown)} {shown!r}, the service answers {got!r}"]
    if isinstance(shown, dict):
        found = []
        if set(shown) != set(got):
            found.append(
                f"{where}: keys the README lacks {sorted(set(got) - set(shown))}, "
                f"keys the service does not answer {sorted(set(shown) - set(got))}"
            )
        for key in shown.keys() & got.keys():
            found += differences(shown[key], got[key], f"{where}.{key}", ids, exact and key not in SAMPLED)
        return found
    if isinstance(shown, list):
        if len(shown) != len(got):
            return [f"{where}: the README shows {len(shown)} items, the service answers {len(got)}"]
        return [
            d
            for i, (s, g) in enumerate(zip(shown, got, strict=True))
            for d in differences(s, g, f"{where}[{i}]", ids, exact)
        ]
    if isinstance(shown, str):
        if "..." in shown:
            return []  # shortened by the README
        ids[shown] = got
        if text_format(shown) != text_format(got):
            return [f"{where}: the README shows {text_format(shown)} ({shown}), the service answers {got}"]
        if text_format(shown) != "text":
            return []  # an id or a time: new in every run
    if exact and shown != got:
        return [f"{where}: the README shows {shown!r}, the service answers {got!r}"]
    return []


LOOP_BODY = " ".join(
    piece.strip()
    for piece in [  # the loop's three commands, in pieces that fit a line; compared with the spaces collapsed
        r"""d=$(curl -s -X POST localhost:8000/v1/policies/$P/decisions""",
        r"""-H 'content-type: application/json' -d '{"state": [1]}')""",
        r"""r=$([ "$(echo "$d" | jq -r '.heads[0].label')" = middle ] && echo 1 || echo -1)""",
        r"""curl -s -o /dev/null -X POST localhost:8000/v1/decisions/$(echo "$d" | jq -r .id)/reward""",
        r"""-H 'content-type: application/json' -d "{\"reward\": $r}" """,
    ]
)


def run_hello_world_loop(client: TestClient, loop: Loop, variables: dict[str, str]) -> None:
    """The README's shell loop, done here: +1 when the policy picks "middle", -1 otherwise."""
    assert " ".join(loop.body.split()) == LOOP_BODY, (
        "the README's loop changed: make run_hello_world_loop do what it does"
    )
    for _ in range(loop.times):
        decision = client.post(f"/v1/policies/{variables['P']}/decisions", json={"state": [1]})
        assert decision.status_code == 201, decision.text
        reward = 1 if decision.json()["heads"][0]["label"] == "middle" else -1
        answer = client.post(f"/v1/decisions/{decision.json()['id']}/reward", json={"reward": reward})
        assert answer.status_code == 200, answer.text


def substituted(command: str, variables: dict[str, str]) -> str:
    def value(match: re.Match[str]) -> str:
        name = match[1] or match[2]
        assert name in variables, f"{command}: ${name} is set by no earlier command of the README"
        return variables[name]

    return re.sub(r"\$(\w+)|\$\{(\w+)\}", value, command)


def send(client: TestClient, command: str) -> Any:
    """Runs one README curl command against the app in process; gives the response."""
    words = shlex.split(command)
    assert words[0] == "curl", command
    method, headers, data, url = None, {}, None, None
    options = iter(words[1:])
    for word in options:
        if word in ("-s", "-i", "-si", "-is"):
            continue  # quiet, show the headers: how the answer is printed
        if word == "-o":
            next(options)
        elif word == "-X":
            method = next(options)
        elif word == "-H":
            name, _, header_value = next(options).partition(":")
            headers[name.strip()] = header_value.strip()
        elif word == "-d":
            data = next(options)
        elif not word.startswith("-") and url is None:
            url = word
        else:
            raise AssertionError(f"{command}: curl's {word} is an option this test does not know")
    assert url is not None and url.removeprefix("http://").startswith("localhost:8000/"), command
    path = url.removeprefix("http://").removeprefix("localhost:8000")
    return client.request(
        method or ("POST" if data is not None else "GET"), path, headers=headers, content=data
    )


def test_the_readme_parses_its_examples_and_shows_every_answer_as_json() -> None:
    """The guard of the test below: it has the README's commands to run, and the answers to compare."""
    curls = [step for step in readme_steps() if isinstance(step, Curl)]
    assert len(curls) >= 8, curls
    assert sum(curl.answer is not None for curl in curls) >= 6, curls
    assert any(isinstance(step, Loop) for step in readme_steps())


def test_the_readme_curl_examples_answer_what_the_readme_shows(client: TestClient) -> None:
    variables: dict[str, str] = {}
    ids: dict[str, str] = {}  # an id the README shows -> the id the service answered in its place
    for step in readme_steps():
        if isinstance(step, Assign):
            assert step.value in ids, f"{step.name}={step.value}: an id no earlier answer of the README shows"
            variables[step.name] = ids[step.value]
            continue
        if isinstance(step, Loop):
            run_hello_world_loop(client, step, variables)
            continue
        command = substituted(step.command, variables)
        response = send(client, command)
        if step.status is not None:
            assert response.status_code == step.status, (step.command, response.text)
        else:
            assert 200 <= response.status_code < 300, (step.command, response.text)
        if step.content_type is not None:
            assert response.headers["content-type"] == step.content_type, step.command
        if step.answer is not None:
            found = differences(step.answer, response.json(), "answer", ids)
            assert not found, f"{step.command}\n" + "\n".join(found)
        if step.assign is not None:
            name, key = step.assign
            variables[name] = str(response.json()[key])


def test_the_readme_links_every_document_of_docs() -> None:
    listed = set(re.findall(r"\]\(docs/([\w.-]+\.md)\)", section("Documentation")))
    present = {path.name for path in (ROOT / "docs").glob("*.md")}
    assert listed == present, f"README.md's Documentation misses {sorted(present - listed)}"
