"""`vigil_tools.hooks` on small random-weight transformers models (built from configs, nothing
downloaded), checked against the model's own computation through the real `vigil sidecar`:
the published M_t of the chosen layer and query head equals the model's eager attention weights
over the visual keys (renormalised over them, averaged over the emitting queries) to 1e-5, the
vision share equals their sum, and each pooled hidden state equals `output_hidden_states`
pooled over the same range. Families: Llama with GQA (OpenVLA's backbone), Llama with llama3
scaled RoPE (published rotated), Gemma with MQA and head_dim 256 over hidden 64 (π0's
PaliGemma), SmolLM (SmolVLA's text model: Llama-shaped, θ = 100 000), and π0's two stacks (the
VLM's visual keys, the action expert's queries over the prefix cache, causal or block mask). A declared RoPE base,
style or position offset that differs from the model's must fail the same comparison.

Needs the `torch` extra (scripts/test-torch.sh); skipped otherwise, and fails instead of
skipping when VIGIL_TORCH_TESTS=1 (the CI stage that installs it)."""

import os
import sys
import time

import numpy as np
import pytest

if os.environ.get("VIGIL_TORCH_TESTS") == "1":
    import torch
    import transformers
else:
    torch = pytest.importorskip("torch")
    transformers = pytest.importorskip("transformers")

import vigil_ipc as ipc
from conftest import HANG_GUARD_S, REPO
from vigil_tools import Publisher, Subscriber, create_node
from vigil_tools.hooks import Camera, TapError, attach

ROWS, COLS = 4, 4                       # one camera's patch grid
FIRST = 1                               # BOS, then the patches
PROMPT = FIRST + ROWS * COLS + 5        # patches + 5 prompt tokens
EMITTING = (PROMPT - 1, PROMPT + 3)     # the last prompt token and 3 action tokens' queries
SEQ = PROMPT + 4
LAYER, HEAD = 2, 1                      # the attention monitor's layer and query head
TOKENS = (FIRST, PROMPT)                # what the hidden taps pool
MASK = np.zeros((ROWS, COLS), np.uint8)
MASK[1:3, 1:3] = 1                      # Ω: the target's patches, from `context`


def llama(**over):
    cfg = dict(vocab_size=96, hidden_size=64, intermediate_size=128, num_hidden_layers=3,
               num_attention_heads=4, num_key_value_heads=2, head_dim=16,
               max_position_embeddings=256, rope_theta=10000.0)
    cfg.update(over)
    return transformers.LlamaForCausalLM(transformers.LlamaConfig(**cfg))


def gemma():
    cfg = transformers.GemmaConfig(vocab_size=96, hidden_size=64, intermediate_size=128,
                                   num_hidden_layers=3, num_attention_heads=4,
                                   num_key_value_heads=1, head_dim=256,
                                   max_position_embeddings=256)
    return transformers.GemmaForCausalLM(cfg)


FAMILIES = {
    "llama_gqa": lambda: llama(),
    "llama3_scaled_rope": lambda: llama(rope_scaling={
        "rope_type": "llama3", "factor": 8.0, "low_freq_factor": 1.0, "high_freq_factor": 4.0,
        "original_max_position_embeddings": 16}, rope_theta=500000.0),
    "gemma_mqa": gemma,
    "smollm": lambda: llama(rope_theta=100000.0, tie_word_embeddings=True),
}


def build(family, seed=0):
    torch.manual_seed(seed)
    model = FAMILIES[family]()
    model.config._attn_implementation = "eager"  # the weights come back (output_attentions)
    return model.eval()


def reference(model, ids, head=HEAD, emitting=EMITTING, tokens=TOKENS):
    """The model's own M_t, vision share and hidden states, from one eager forward pass."""
    with torch.no_grad():
        out = model(ids, output_attentions=True, output_hidden_states=True)
    w = out.attentions[LAYER - 1][0, head].double().numpy()
    w = w[emitting[0]:emitting[1], FIRST:FIRST + ROWS * COLS]
    m = (w / w.sum(axis=1, keepdims=True)).mean(axis=0)
    hidden = {layer: h[0, tokens[0]:tokens[1]].double().mean(0).numpy()
              for layer, h in enumerate(out.hidden_states)}
    return m.reshape(ROWS, COLS), float(w.sum(axis=1).mean()), hidden


def model_dir(tmp_path, taps, n_heads, head=HEAD):
    """attention.toml and thresholds for the tapped model: the attention monitor alone."""
    tiny = (REPO / "monitor-models" / "tiny" / "attention.toml").read_text()
    body = tiny[tiny.index("[selection]"):]
    mid = f"{taps.model_ids[LAYER]:016x}"
    (tmp_path / "attention.toml").write_text(
        f'schema = 1\nlayer = {LAYER}\nhead = {head}\nradius_patches = 1.5\n'
        f'model_id = "{mid}"\naction_model_id = "{taps.action_model_id:016x}"\n'
        f'n_heads = {n_heads}\n\n{body}')
    (tmp_path / "thresholds.toml").write_text(
        f'schema = 1\nmodel_id = "{mid}"\n\n[thresholds]\nversion = 1\nprobe_approach_m = 1.0\n'
        'probe_close_m = 1.0\nmin_lift = 0.0\nsafe_alarm = 1.0\nlift_window = 1\n')
    return tmp_path


def context(pub, episode, step):
    """`context`: one static camera whose 4×4 patch grid the target mask marks."""
    h = ipc.ContextHeader(common=pub.common(episode, step))
    d = h.decoding
    d.action_dim, d.action_space = 7, ipc.ActionSpace.DELTA_EE
    d.rotation_repr, d.delta_frame = ipc.RotationRepr.EULER_XYZ, ipc.DeltaFrame.BASE
    d.translation_scale_m, d.rotation_scale_rad = 0.01, 0.1
    d.gripper_index, d.gripper_threshold, d.gripper_sign = 6, 0.0, 1.0
    d.translation_index, d.rotation_index = 0, 3
    for i in range(7):
        d.low[i], d.high[i], d.unnormalize_mask[i] = -1.0, 1.0, int(i < 6)
    h.n_cameras = 1
    c = h.cameras[0]
    c.camera_index, c.mount, c.convention = 0, ipc.CameraMount.STATIC, ipc.CameraConvention.OPENCV
    c.image_width = c.image_height = c.model_width = c.model_height = 64
    c.patch_size, c.first_token, c.grid_rows, c.grid_cols = 16, FIRST, ROWS, COLS
    c.fx = c.fy = 64.0
    c.cx = c.cy = 32.0
    c.affine[:] = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0]
    c.pose.quat_xyzw[:] = [0.0, 0.0, 0.0, 1.0]
    pub.context(h, masks=[MASK])


def robot_state(pub):
    t = time.monotonic_ns()
    h = ipc.RobotStateHeader(common=ipc.new_common(ipc.Source.NONE, 0, 0, t_capture_ns=t),
                             t_state_ns=t, gripper=0.08)
    h.ee_pose.position[:], h.ee_pose.quat_xyzw[:] = [0.45, 0.0, 0.3], [1.0, 0.0, 0.0, 0.0]
    pub.send_raw("robot_state", h)


class Rig:
    """A sidecar judging the attention monitor alone, and the test's own subscribers."""

    def __init__(self, env, vigil, tmp_path, taps, n_heads, head=HEAD):
        self.side = vigil("sidecar", "--models", str(model_dir(tmp_path, taps, n_heads, head)),
                          "--safe", "none", "--json")
        self.side.wait_event("sidecar")
        node = create_node("py-hooks-test")
        self.monitor = Subscriber("monitor", prefix=env.prefix, node=node)
        self.maps = Subscriber("attention_map", prefix=env.prefix, node=node)

    def events(self):
        """The sidecar's JSON events so far (for messages)."""
        while not self.side.q.empty():
            v = self.side.q.get()
            if v is not None:
                self.side.seen.append(v)
        return [e for e in self.side.seen if e.get("event") != "sidecar"]

    def step(self, pub, taps, run, episode, step, **ranges):
        """Runs `run()` (the model) inside a tapped step, publishes context and action, and
        returns the sidecar's (result, map) for that step."""
        robot_state(pub)  # at or before the step's capture, and after it below
        context(pub, episode, step)
        with taps.step(episode=episode, step=step, **ranges):
            run()
        pub.action(np.zeros((1, 7), np.float32), episode=episode, step=step, exec_horizon=1,
                   control_period_ns=50_000_000, model_id=taps.action_model_id)
        robot_state(pub)  # the state stream passes the step's capture time
        return self.result(episode, step)

    def result(self, episode, step):
        """The sidecar's (result header, M_t grid) for the step."""
        result = grid = None
        deadline = HANG_GUARD_S * 1e9 + ipc_now()
        while result is None or grid is None:
            assert ipc_now() < deadline, f"no result for step {step}: {self.side.stderr()}"
            for f in self.monitor.wait(0.05):
                if (f.header.common.episode, f.header.common.step) == (episode, step):
                    result = f.header
            for f in self.maps.drain():
                if (f.header.common.episode, f.header.common.step) == (episode, step):
                    cam = f.header.cameras[0]
                    grid = np.frombuffer(f.payload, np.float32, cam.rows * cam.cols,
                                         cam.offset).reshape(cam.rows, cam.cols)
        return result, grid


def ipc_now():
    return time.monotonic_ns()


def publisher(env):
    return Publisher(prefix=env.prefix)


def tap(model, pub, **over):
    opts = dict(checkpoint="hooks-test", hidden_layers=[0, 1, LAYER, 3], tokens=TOKENS,
                attention_layer=LAYER, cameras=[Camera(0, FIRST, ROWS, COLS)], emitting=EMITTING)
    opts.update(over)
    return attach(model, pub, **opts)


def open_ports(pub, taps, hidden=False):
    """Sizes the ports whose subscribers are awaited (the sidecar's: attention, action and
    context; the test's own: hidden)."""
    for signal, layer in [("k_vis", LAYER), ("q_act", LAYER), ("action", None), ("context", None),
                          ("robot_state", None),
                          *([("hidden", layer) for layer in taps.model_ids] if hidden else [])]:
        pub.open(signal, layer, max_payload=1 << 20)


@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_published_attention_is_the_models_own(env, vigil, tmp_path, family):
    model = build(family)
    ids = torch.randint(1, 96, (1, SEQ), generator=torch.Generator().manual_seed(1))
    want_map, want_share, want_hidden = reference(model, ids)
    pub = publisher(env)
    taps = tap(model, pub)
    n_heads = model.config.num_attention_heads
    rig = Rig(env, vigil, tmp_path, taps, n_heads)
    open_ports(pub, taps)
    pub.wait_for_subscribers(1, timeout=HANG_GUARD_S)

    # Step 0: one forward pass over the whole sequence (teacher forcing).
    result, got = rig.step(pub, taps, lambda: model(ids), 1, 0)
    assert taps.rope_applied == (family == "llama3_scaled_rope"), taps.rope_reason
    np.testing.assert_allclose(got, want_map, atol=1e-5)
    assert abs(result.vision_share - want_share) < 1e-5, (result.vision_share, want_share,
                                                          result.reasons, rig.events())
    assert abs(result.c_t - float((want_map * MASK).sum())) < 1e-5

    # Step 1: greedy generation with a KV cache, the emitting queries one decode step at a time.
    prompt = ids[:, :PROMPT]
    with torch.no_grad():
        gen = {}
        # No padding (token ids start at 1): generate's positions are 0… as in the reference.
        result, got = rig.step(pub, taps, lambda: gen.update(out=model.generate(
            prompt, attention_mask=torch.ones_like(prompt), max_new_tokens=SEQ - PROMPT,
            do_sample=False, pad_token_id=0)), 1, 1)
    want_map, want_share, _ = reference(model, gen["out"][:, :SEQ])
    np.testing.assert_allclose(got, want_map, atol=1e-5)
    assert abs(result.vision_share - want_share) < 1e-5

    # Step 2: another instruction, 2 prompt tokens shorter: the emitting queries move with it.
    short = torch.cat([ids[:, :PROMPT - 2], ids[:, PROMPT:]], dim=1)
    moved = (EMITTING[0] - 2, EMITTING[1] - 2)
    want_map, want_share, _ = reference(model, short, emitting=moved)
    with torch.no_grad():
        result, got = rig.step(pub, taps, lambda: model(short), 1, 2,
                               emitting=moved, tokens=(FIRST, PROMPT - 2))
    np.testing.assert_allclose(got, want_map, atol=1e-5)
    assert abs(result.vision_share - want_share) < 1e-5
    assert result.valid & ipc.Validity.VISION_SHARE and result.valid & ipc.Validity.ATTENTION


def paligemma():
    """transformers' PaliGemma (π0's backbone class): a SigLIP tower (bidirectional: not a
    decoder the taps pick) and a Gemma language model whose prefix — image tokens, BOS, prompt —
    attends both ways (prefix-LM), so an emitting query inside it sees later prompt tokens."""
    torch.manual_seed(0)
    vision = transformers.SiglipVisionConfig(hidden_size=32, intermediate_size=64,
                                             num_hidden_layers=1, num_attention_heads=2,
                                             image_size=32, patch_size=8)
    text = transformers.GemmaConfig(vocab_size=128, hidden_size=64, intermediate_size=128,
                                    num_hidden_layers=3, num_attention_heads=4,
                                    num_key_value_heads=1, head_dim=32)
    cfg = transformers.PaliGemmaConfig(vision_config=vision, text_config=text,
                                       image_token_index=127, projection_dim=64)
    model = transformers.PaliGemmaForConditionalGeneration(cfg).eval()
    for c in (model.config, model.config.text_config, model.config.vision_config):
        c._attn_implementation = "eager"
    return model


class Recorder:
    """A publisher that keeps what it is asked to send (the taps' frames, before any
    transport), for checks that do not need the sidecar."""

    def __init__(self):
        self.sent = {}

    def __getattr__(self, signal):
        return lambda layer, *args, **kw: self.sent.setdefault(signal, {}).update(
            {layer: (args, kw)})


def test_paligemma_image_tokens_and_a_bidirectional_prefix():
    """The real multimodal class: the taps pick the language model (not the SigLIP tower),
    the visual keys are the image features merged into `inputs_embeds`, positions are
    PaliGemma's own (1-based), and the emitting queries sit inside the prefix-LM block, whose
    log-sum-exp must follow the model's bidirectional mask. Checked in-process against the
    model's eager weights, every head (the sidecar's view of one head: the next test)."""
    model = paligemma()
    n_img = ROWS * COLS  # a 32 × 32 image in 8 × 8 patches
    ids = torch.cat([torch.full((1, n_img), 127), torch.tensor([[2]]),
                     torch.randint(3, 120, (1, 6), generator=torch.Generator().manual_seed(5))],
                    dim=1)
    pixels = torch.randn(1, 3, 32, 32, generator=torch.Generator().manual_seed(6))
    inputs = dict(input_ids=ids, pixel_values=pixels, token_type_ids=torch.zeros_like(ids))
    emitting = (n_img + 2, n_img + 7)  # prompt tokens, each attending to the whole prefix
    with torch.no_grad():
        out = model(**inputs, output_attentions=True, output_hidden_states=True)
    weights = out.attentions[LAYER - 1][0].double().numpy()  # [heads, T, T]
    assert weights[HEAD, emitting[0], emitting[1] - 1] > 0, "the prefix is not bidirectional"
    pub = Recorder()
    taps = attach(model, pub, checkpoint="paligemma-tiny", hidden_layers=[0, 3],
                  tokens=(0, n_img + 7), attention_layer=LAYER,
                  cameras=[Camera(0, 0, ROWS, COLS)], emitting=emitting)
    assert taps.decoder is model.model.language_model
    with taps.step(episode=5, step=0), torch.no_grad():
        model(**inputs)
    for layer in (0, 3):
        (row,), kw = pub.sent["hidden"][layer]
        want = out.hidden_states[layer][0, :n_img + 7].double().mean(0).numpy()
        np.testing.assert_allclose(row[0], want, rtol=1e-5, atol=1e-5)
    (k, k_pos), kk = pub.sent["k_vis"][LAYER]
    (q, q_pos), kq = pub.sent["q_act"][LAYER]
    assert list(k_pos) == list(range(1, n_img + 1)), "PaliGemma's positions start at 1"
    if not kk["rope_applied"]:
        k, q = (rot_half(x, p, kk["rope_base"]) for x, p in ((k, k_pos), (q, q_pos)))
    s = kq["softmax_scale"] * np.einsum("rhd,vd->rhv", q.astype(np.float64), k[:, 0])
    got = np.exp(s - s.max(-1, keepdims=True))
    got /= got.sum(-1, keepdims=True)
    w = weights[:, emitting[0]:emitting[1], :n_img].transpose(1, 0, 2)  # [rows, heads, vis]
    np.testing.assert_allclose(got, w / w.sum(-1, keepdims=True), atol=1e-6)
    share = np.exp(s - kq["lse"][..., None]).sum(-1)
    np.testing.assert_allclose(share, w.sum(-1), atol=1e-5)


def test_paligemma_through_the_sidecar(env, vigil, tmp_path):
    """The same PaliGemma step through the real sidecar: M_t and the vision share are the
    model's own inside its bidirectional prefix."""
    model = paligemma()
    n_img = ROWS * COLS
    ids = torch.cat([torch.full((1, n_img), 127), torch.tensor([[2]]),
                     torch.randint(3, 120, (1, 6), generator=torch.Generator().manual_seed(5))],
                    dim=1)
    pixels = torch.randn(1, 3, 32, 32, generator=torch.Generator().manual_seed(6))
    inputs = dict(input_ids=ids, pixel_values=pixels, token_type_ids=torch.zeros_like(ids))
    emitting = (n_img + 2, n_img + 7)
    with torch.no_grad():
        out = model(**inputs, output_attentions=True)
    w = out.attentions[LAYER - 1][0, HEAD].double().numpy()[emitting[0]:emitting[1], :n_img]
    want_map = (w / w.sum(axis=1, keepdims=True)).mean(axis=0).reshape(ROWS, COLS)
    want_share = float(w.sum(axis=1).mean())
    pub = publisher(env)
    taps = attach(model, pub, checkpoint="paligemma-tiny", attention_layer=LAYER,
                  cameras=[Camera(0, 0, ROWS, COLS)], emitting=emitting)
    rig = Rig(env, vigil, tmp_path, taps, 4)
    open_ports(pub, taps)
    pub.wait_for_subscribers(1, timeout=HANG_GUARD_S)
    with torch.no_grad():
        result, got = rig.step(pub, taps, lambda: model(**inputs), 5, 0)
    np.testing.assert_allclose(got, want_map, atol=1e-5)
    assert abs(result.vision_share - want_share) < 1e-5, (result.vision_share, want_share)


def rot_half(x, pos, theta):
    """Half-split RoPE in f64 (the contract's definition), x [rows, heads, d]."""
    x = x.astype(np.float64)
    d = x.shape[-1]
    ang = np.asarray(pos, np.float64)[:, None] * theta ** (-np.arange(d // 2) * 2.0 / d)[None]
    c, s = np.cos(ang)[:, None], np.sin(ang)[:, None]
    a, b = x[..., :d // 2], x[..., d // 2:]
    return np.concatenate([a * c - b * s, b * c + a * s], -1)


def pi0_like():
    """π0's shape: a Gemma VLM runs the prefix (images, prompt) and fills the cache; an action
    expert (another Gemma, narrower, the same heads and head_dim) runs the action tokens over
    that cache. The visual keys are the VLM's, the emitting queries the expert's."""
    torch.manual_seed(0)
    cfg = dict(num_hidden_layers=3, num_attention_heads=4, num_key_value_heads=1, head_dim=32)
    vlm = transformers.GemmaForCausalLM(transformers.GemmaConfig(
        vocab_size=96, hidden_size=64, intermediate_size=128, **cfg))
    expert = transformers.GemmaModel(transformers.GemmaConfig(
        vocab_size=8, hidden_size=48, intermediate_size=96, **cfg))
    for m in (vlm, expert):
        m.config._attn_implementation = "eager"
        m.eval()
    return torch.nn.ModuleDict({"vlm": vlm, "expert": expert})


@pytest.mark.parametrize("mask", ["causal", "block"])
def test_pi0_expert_queries_over_the_vlm_prefix(env, vigil, tmp_path, mask):
    """`queries_decoder=`: M_t of the expert's queries over the VLM's visual keys equals the
    expert's own attention weights; with π0's block mask (action tokens see each other, not
    causal) the log-sum-exp follows the mask the model used."""
    both = pi0_like()
    ids = torch.randint(1, 96, (1, PROMPT), generator=torch.Generator().manual_seed(3))
    actions = torch.randn(1, 5, 48, generator=torch.Generator().manual_seed(4))
    emitting = (PROMPT, PROMPT + 5)
    block = torch.ones(1, 1, 5, PROMPT + 5, dtype=torch.bool) if mask == "block" else None

    def run(output_attentions=False):
        with torch.no_grad():
            prefix = both["vlm"].model(ids, use_cache=True)
            return both["expert"](inputs_embeds=actions, cache=prefix.cache, attention_mask=block,
                                  output_attentions=output_attentions)

    w = run(True).attentions[LAYER - 1][0, HEAD].double().numpy()[:, FIRST:FIRST + ROWS * COLS]
    want_map = (w / w.sum(axis=1, keepdims=True)).mean(axis=0).reshape(ROWS, COLS)
    want_share = float(w.sum(axis=1).mean())
    pub = publisher(env)
    taps = attach(both, pub, checkpoint="pi0-like", decoder="vlm.model", queries_decoder="expert",
                  attention_layer=LAYER, cameras=[Camera(0, FIRST, ROWS, COLS)],
                  emitting=emitting)
    rig = Rig(env, vigil, tmp_path, taps, 4)
    open_ports(pub, taps)
    pub.wait_for_subscribers(1, timeout=HANG_GUARD_S)
    result, got = rig.step(pub, taps, run, 2, 0)
    np.testing.assert_allclose(got, want_map, atol=1e-5)
    assert abs(result.vision_share - want_share) < 1e-5, (result.vision_share, want_share)
    with pytest.raises(TapError, match="2 language-model stacks"):
        attach(both, pub, checkpoint="x", attention_layer=LAYER,
               cameras=[Camera(0, FIRST, ROWS, COLS)], emitting=emitting)


class StandInLeRobotPolicy(torch.nn.Module):
    """A LeRobot policy's interface (`predict_action_chunk` over a batch dict) around a
    transformers Llama backbone, the taps' side of it: greedy action tokens decoded as
    OpenVLA's bins (one action of 7 dims per inference)."""

    def __init__(self):
        super().__init__()
        self.backbone = build("llama_gqa")

    def predict_action_chunk(self, batch):
        ids = batch["observation.language.tokens"]
        out = self.backbone.generate(ids, attention_mask=torch.ones_like(ids), max_new_tokens=7,
                                     do_sample=False, pad_token_id=0)
        return (out[:, ids.shape[1]:].float() / 48.0 - 1.0)[:, None, :]  # [B, 1, 7]


def test_a_lerobot_style_policy_is_judged_through_its_backbone(env, vigil, tmp_path):
    """examples/policy_adapters.py's LeRobotVLA with taps on the policy's backbone: every step
    gets a sidecar result for the chunk the policy emitted, with its M_t the model's own."""
    sys.path.insert(0, str(REPO / "tools" / "python" / "examples"))
    from policy_adapters import LeRobotVLA

    policy = StandInLeRobotPolicy().eval()
    pub = publisher(env)
    emitting = (PROMPT - 1, PROMPT + 6)
    taps = tap(policy, pub, emitting=emitting, hidden_layers=[LAYER])
    rig = Rig(env, vigil, tmp_path, taps, 4)
    actions = Subscriber("action", prefix=env.prefix, node=create_node("py-actions"),
                         port_name="py-actions")
    open_ports(pub, taps)
    pub.wait_for_subscribers(1, timeout=HANG_GUARD_S)
    vla = LeRobotVLA(policy, pub, taps=taps, exec_horizon=1, control_period_ns=50_000_000)
    for step in range(2):
        ids = torch.randint(1, 96, (1, PROMPT), generator=torch.Generator().manual_seed(step))
        robot_state(pub)
        context(pub, 4, step)
        chunk = vla.act({"observation.language.tokens": ids}, episode=4, step=step)
        robot_state(pub)
        result, got = rig.result(4, step)
        (sent,) = [f for f in actions.wait(HANG_GUARD_S) if f.header.common.step == step]
        assert np.array_equal(sent.array(np.float32, chunk.shape), chunk)
        assert result.chunk_digest == ipc.chunk_digest(4, step, 0, ipc.Source.BASE, chunk)
        with torch.no_grad():
            full = policy.backbone.generate(ids, attention_mask=torch.ones_like(ids),
                                            max_new_tokens=7, do_sample=False, pad_token_id=0)
        want_map, want_share, _ = reference(policy.backbone, full[:, :PROMPT + 6],
                                            emitting=emitting)
        np.testing.assert_allclose(got, want_map, atol=1e-5)
        assert abs(result.vision_share - want_share) < 1e-5


def test_pooled_hidden_states_are_output_hidden_states(env, tmp_path):
    """Every layer 0…L, through shared memory, against `output_hidden_states` pooled."""
    model = build("gemma_mqa")  # Gemma scales its embeddings inside the model: layer 0 sees it
    ids = torch.randint(1, 96, (1, SEQ), generator=torch.Generator().manual_seed(2))
    _, _, want = reference(model, ids)
    pub = Publisher(prefix=env.prefix)
    taps = tap(model, pub, hidden_layers=[0, 1, 2, 3], attention_layer=None)
    for layer in range(4):
        pub.open("hidden", layer)
    subs = {layer: Subscriber("hidden", prefix=env.prefix, layer=layer,
                              node=create_node("py-hidden"), port_name=f"t{layer}")
            for layer in range(4)}
    pub.wait_for_subscribers(1, timeout=HANG_GUARD_S)
    with taps.step(episode=3, step=0), torch.no_grad():
        model(ids)
    for layer, sub in subs.items():
        (f,) = sub.drain()
        h = f.header
        assert (h.pooled, h.n_tokens, h.pooled_range.start, h.pooled_range.end) == \
            (1, 1, *TOKENS)
        assert h.common.model_id == ipc.model_id("hooks-test", layer, "mean")
        np.testing.assert_allclose(f.array(np.float32), want[layer], rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("wrong", ["rope_base", "rope_style", "position_offset"])
def test_wrong_rope_metadata_fails_the_comparison(env, vigil, tmp_path, wrong, monkeypatch):
    """The same comparison with one declared RoPE fact wrong: M_t must differ from the model's
    (or the sidecar must refuse the step's share), so the exactness above is not vacuous."""
    model = build("llama_gqa")
    ids = torch.randint(1, 96, (1, SEQ), generator=torch.Generator().manual_seed(1))
    want_map, want_share, _ = reference(model, ids)
    pub = publisher(env)
    taps = tap(model, pub)
    rig = Rig(env, vigil, tmp_path, taps, model.config.num_attention_heads)
    open_ports(pub, taps)
    pub.wait_for_subscribers(1, timeout=HANG_GUARD_S)
    real_k, real_q = pub.k_vis, pub.q_act

    def lie(send):
        def wrapped(layer, x, pos, **kw):
            if wrong == "rope_base":
                kw["rope_base"] = 500000.0
            elif wrong == "rope_style":
                kw["rope_style"] = "interleaved"
            elif "cameras" in kw:  # the keys' positions off by one (BOS forgotten)
                pos = pos + 1
            return send(layer, x, pos, **kw)
        return wrapped

    monkeypatch.setattr(pub, "k_vis", lie(real_k))
    monkeypatch.setattr(pub, "q_act", lie(real_q))
    result, got = rig.step(pub, taps, lambda: model(ids), 1, 0)
    # The criteria the exactness test passes with: M_t to 1e-5 and the share to 1e-5.
    map_err = float(np.abs(got - want_map).max())
    share_err = abs(result.vision_share - want_share)  # NaN (refused) compares as not < 1e-5
    print(wrong, map_err, result.vision_share, want_share)
    assert not (map_err < 1e-5 and share_err < 1e-5), \
        "a wrong RoPE declaration gave the model's attention"
    # and by a margin far above the exact path's error (≤ 1e-8 here)
    assert map_err > 1e-4 or not share_err < 1e-3, (map_err, share_err)


def test_a_wrong_layer_range_or_camera_is_a_clear_error(env):
    model = build("llama_gqa")
    pub = Publisher(prefix=env.prefix)
    with pytest.raises(TapError, match="layer 7 outside 0..3"):
        tap(model, pub, hidden_layers=[7])
    with pytest.raises(TapError, match="overlaps"):
        tap(model, pub, cameras=[Camera(0, 1, 2, 2), Camera(1, 3, 2, 2)])
    scaled = build("llama3_scaled_rope")
    with pytest.raises(TapError, match="cannot rotate this model's RoPE"):
        tap(scaled, pub, rope="vigil")  # refused after the hidden taps were registered
    # Refused taps leave no hook behind.
    for m in (model, scaled):
        hooks = sum(len(x._forward_hooks) + len(x._forward_pre_hooks) for x in m.modules())
        assert hooks == 0, f"{hooks} hooks left on the model"
    # A token range past the step's sequence: refused at publish, nothing sent.
    taps = tap(model, pub, emitting=(SEQ - 1, SEQ + 2))
    ids = torch.randint(0, 96, (1, SEQ))
    with pytest.raises(TapError, match=rf"emitting queries at sequence indices {SEQ}..{SEQ + 2}"):
        with taps.step(episode=1, step=0), torch.no_grad():
            model(ids)
    taps.detach()
    taps = tap(model, pub, tokens=(1, SEQ + 5))
    with pytest.raises(TapError, match=rf"hidden layer 0: tokens 1..{SEQ + 5} asked"):
        with taps.step(episode=1, step=0), torch.no_grad():
            model(ids)
    assert not pub._ports.get(("k_vis", LAYER)), "a refused step sent frames"


def test_the_models_forward_is_unchanged_by_the_taps(env):
    model = build("llama_gqa")
    ids = torch.randint(0, 96, (1, SEQ))
    with torch.no_grad():
        before = model(ids).logits
        taps = tap(model, Publisher(prefix=env.prefix))
        with taps.step(episode=1, step=0):
            during = model(ids).logits
        taps.detach()
    assert torch.equal(before, during)


