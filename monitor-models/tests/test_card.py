"""The model card says what made each file: the recipe's command and data, and any head
retrained alone afterwards."""
import json

from vigil_train import card


def test_the_card_names_a_head_retrained_after_the_directory(tmp_path):
    recipe = {
        "profile": "tiny",
        "command": "scripts/models.sh tiny",
        "machine": "CPU A (2 cores)",
        "data": ["vigil sim --offline --profile tiny --episodes 10 --out t.mcap"],
        "retrained": [
            {"head": "probe", "command": "python -m vigil_train probe --seeds 1,2", "machine": "CPU B (2 cores)",
             "why": "its spread over seeds"}
        ],
    }
    (tmp_path / "recipe.json").write_text(json.dumps(recipe))
    text = card.write(tmp_path).read_text()
    assert "made by `scripts/models.sh tiny` on CPU A (2 cores)" in text
    assert "- `vigil sim --offline --profile tiny --episodes 10 --out t.mcap`" in text
    assert "Retrained since: `probe` by `python -m vigil_train probe --seeds 1,2` on CPU B (2 cores) (its spread over seeds)." in text


def test_a_recipe_without_retrained_heads_says_nothing_of_them(tmp_path):
    (tmp_path / "recipe.json").write_text(json.dumps(
        {"profile": "tiny", "command": "c", "machine": "m", "data": []}))
    assert "Retrained" not in card.write(tmp_path).read_text()
