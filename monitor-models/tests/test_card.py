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


def test_a_probe_without_its_baseline_says_so(tmp_path):
    scores = {"r2": [0.99, 0.98, 0.97], "rmse_m": 0.019, "median_error_m": 0.012}
    probe = {"model_id": "00000000000000aa", "layer": 8, "metrics": {
        "held_out": {"episodes": 10, "rows": 300}, "train": {"episodes": 40, "rows": 1200}, "mlp": scores}}
    (tmp_path / "probe.json").write_text(json.dumps(probe))
    text = card.write(tmp_path).read_text()
    assert "| PCA + MLP | 0.990 / 0.980 / 0.970 | 1.9 cm | 1.2 cm |" in text
    assert "No ridge baseline in this run (`--no-baseline`)." in text
    probe["metrics"]["ridge"] = scores
    (tmp_path / "probe.json").write_text(json.dumps(probe))
    text = card.write(tmp_path).read_text()
    assert "ridge (linear baseline)" in text and "No ridge baseline" not in text
