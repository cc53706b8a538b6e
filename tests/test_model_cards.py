"""Model cards of the shipped policies (`policies/pretrained/NAME.md`): one per shipped
policy, with the sections a card needs, evaluation tables equal to the committed
evaluation JSON, and the status line that `taichi-quad list-pretrained` prints."""
import json
import re

import pytest

from policies.cli import pretrained
from policies.shipped import pretrained_dir, shipped_names

SECTIONS = ("## What it is for", "## How it was trained", "## Evaluation", "## Known failure modes", "## License")
TABLE = re.compile(r"<!-- evaluation: (\S+) -->\n(.*?)\n<!-- /evaluation -->", re.S)


@pytest.mark.parametrize("name", shipped_names())
def test_every_shipped_policy_has_a_card_with_its_sections(name):
    card = pretrained.card_of(name)
    assert card is not None, f"no policies/pretrained/{name}.md"
    assert card.startswith(f"# Model card: `{name}`")
    for section in SECTIONS:
        assert section in card, (name, section)
    assert "taichi-quad train" in card  # the command that trained it
    assert pretrained.card_status(card) != "no model card"


@pytest.mark.parametrize("name", shipped_names())
def test_card_evaluation_tables_equal_the_committed_json(name):
    tables = TABLE.findall(pretrained.card_of(name))
    assert tables, f"{name}.md has no evaluation table"
    for filename, body in tables:
        report = json.loads(pretrained_dir().joinpath(filename).read_text())
        assert report["checkpoint"].endswith(f"{name}.pt")
        assert body == pretrained.evaluation_table(report), (name, filename)


def test_list_pretrained_prints_each_card_status(capsys):
    assert pretrained.run(type("Args", (), {"json": None})()) == 0
    out = capsys.readouterr().out
    for name in shipped_names():
        assert pretrained.card_status(pretrained.card_of(name)) in out


def test_card_status_is_the_status_line():
    assert pretrained.card_status("# Model card: `x`\n\n**Status:** flies forests.\n") == "flies forests."
    assert pretrained.card_status(None) == "no model card"
