"""configs/train/paraphrases-mt5.yml, the training paraphrases of the instruction
augmentation: its keys are the five default tasks' recorded instructions, and none
of its strings is a training instruction or one of the robustness suite's held-out
paraphrases (training on those would leak the `language` evaluation)."""
import pathlib
import sys

import yaml

ROOT = pathlib.Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "nodes" / "metaworld-sim"))

import perturb  # noqa: E402


def instructions():
    # metaworld_sim imports the simulator; its INSTRUCTIONS table is read from the source instead.
    import ast
    tree = ast.parse((ROOT / "nodes" / "metaworld-sim" / "metaworld_sim.py").read_text())
    for node in tree.body:
        if isinstance(node, ast.AnnAssign) and getattr(node.target, "id", "") == "INSTRUCTIONS":
            return ast.literal_eval(node.value)
    raise AssertionError("INSTRUCTIONS not found in metaworld_sim.py")


def norm(s):
    return " ".join(s.lower().split())


def test_training_paraphrases_cover_the_default_tasks_and_never_the_held_out_ones():
    table = yaml.safe_load((ROOT / "configs" / "train" / "paraphrases-mt5.yml").read_text())
    ins = instructions()
    assert set(table) == {ins[t] for t in perturb.PARAPHRASES}, "keys = the five default tasks' instructions"
    held_out = {norm(p) for ps in perturb.PARAPHRASES.values() for p in ps}
    training = {norm(s) for s in ins.values()}
    for key, alts in table.items():
        assert len(alts) >= 3, key
        assert len({norm(a) for a in alts}) == len(alts), f"duplicates under '{key}'"
        for a in alts:
            assert norm(a) not in held_out, f"'{a}' is a held-out evaluation paraphrase"
            assert norm(a) not in training, f"'{a}' is a training instruction"
