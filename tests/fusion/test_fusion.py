"""The Task Fusion Decoder, matcher and losses: against brute force and hand computation, masks, task subsets,
and a tiny model that overfits one batch."""

from __future__ import annotations

import itertools
import math

import pytest
import torch
from torchvision.ops import box_convert, generalized_box_iou

from lerobot_tfd import FusionConfig, TFDEncoder, TFDModel
from lerobot_tfd.data.contract import one_hot_pnr, pack_boxes, uniform_pnr
from lerobot_tfd.fusion import HungarianMatcher, TaskFusionDecoder, TFDCriterion, UncertaintyWeighting

T = 4


def tiny_config(**kw) -> FusionConfig:
    return FusionConfig(
        **{
            "num_frames": T,
            "d_model": 32,
            "num_heads": 4,
            "num_layers": 2,
            "dim_feedforward": 64,
            "dropout": 0.0,
            **kw,
        }
    )


def make_batch(n: int = 4, scod_boxes=None, oscc=(1, 0, 1, 0), masks=None) -> dict:
    masks = masks or {}
    scod_boxes = scod_boxes or [
        [[0.3, 0.4, 0.2, 0.2]],
        [[0.6, 0.5, 0.3, 0.4], [0.2, 0.2, 0.1, 0.1]],
        [],
        [[0.5, 0.5, 0.5, 0.5]],
    ]
    packed = [
        pack_boxes(
            torch.tensor(b).reshape(-1, 4), torch.tensor([i % 2 for i in range(len(b))], dtype=torch.long)
        )
        for b in scod_boxes[:n]
    ]
    pnr = [one_hot_pnr(T, 1) if o else uniform_pnr(T) for o in oscc[:n]]
    return {
        "frames": torch.randint(0, 256, (n, T, 3, 32, 32), dtype=torch.uint8),
        "oscc_label": torch.tensor(oscc[:n]),
        "oscc_mask": torch.tensor(masks.get("oscc", [True] * n)),
        "pnr_target": torch.stack(pnr),
        "pnr_mask": torch.tensor(masks.get("pnr", [True] * n)),
        "keyframe": torch.tensor([1, 2, 0, 3][:n]),
        "boxes": torch.stack([p["boxes"] for p in packed]),
        "box_labels": torch.stack([p["box_labels"] for p in packed]),
        "box_mask": torch.stack([p["box_mask"] for p in packed]),
        "scod_mask": torch.tensor(masks.get("scod", [True] * n)),
        "clip_id": [f"clip{i}" for i in range(n)],
    }


# ---------------------------------------------------------------------------------------------------- matcher
def _brute_force(cost: torch.Tensor) -> float:
    q, n = cost.shape
    return min(sum(cost[p[j], j] for j in range(n)) for p in itertools.permutations(range(q), n))


@pytest.mark.parametrize("seed", range(6))
def test_matcher_equals_brute_force(seed):
    g = torch.Generator().manual_seed(seed)
    q, c = 5, 3
    sizes = [int(torch.randint(0, 5, (1,), generator=g)) for _ in range(3)]
    logits = torch.randn(3, q, c + 1, generator=g)
    boxes = torch.rand(3, q, 4, generator=g) * 0.4 + 0.1
    targets = [
        {"labels": torch.randint(0, c, (n,), generator=g), "boxes": torch.rand(n, 4, generator=g) * 0.4 + 0.1}
        for n in sizes
    ]
    matcher = HungarianMatcher(1.0, 5.0, 2.0)
    matches = matcher(logits, boxes, targets)
    for i, ((rows, cols), tgt) in enumerate(zip(matches, targets, strict=True)):
        n = len(tgt["labels"])
        assert len(rows) == len(cols) == min(q, n)
        if n == 0:
            continue
        prob = logits[i].softmax(-1)
        cost = (
            -prob[:, tgt["labels"]]
            + 5.0 * torch.cdist(boxes[i], tgt["boxes"], p=1)
            - 2.0
            * generalized_box_iou(
                box_convert(boxes[i], "cxcywh", "xyxy"), box_convert(tgt["boxes"], "cxcywh", "xyxy")
            )
        )
        assert sorted(cols.tolist()) == list(range(n))
        torch.testing.assert_close(
            cost[rows, cols].sum(), torch.as_tensor(_brute_force(cost)), rtol=1e-5, atol=1e-5
        )
    with pytest.raises(ValueError, match="all matching costs are 0"):
        HungarianMatcher(0, 0, 0)


# --------------------------------------------------------------------------------------------- losses by hand
def test_oscc_and_pnr_losses_by_hand():
    crit = TFDCriterion(tiny_config(tasks="time"))
    out = {
        "oscc_logits": torch.tensor([[2.0, 0.0], [0.0, 1.0], [5.0, -5.0]]),
        "pnr_logits": torch.tensor([[1.0, 2.0, 3.0, 4.0], [0.0, 0.0, 0.0, 0.0], [9.0, 9.0, 9.0, 9.0]]),
    }
    batch = {
        "oscc_label": torch.tensor([1, 1, 0]),
        "oscc_mask": torch.tensor([True, True, False]),
        "pnr_target": torch.stack([one_hot_pnr(T, 3), uniform_pnr(T), uniform_pnr(T)]),
        "pnr_mask": torch.tensor([True, True, False]),
    }
    ce = (-math.log(math.exp(0) / (math.exp(2) + 1)) - math.log(math.e / (1 + math.e))) / 2
    torch.testing.assert_close(crit.loss_oscc(out, batch), torch.tensor(ce))
    p0 = torch.tensor([1.0, 2, 3, 4]).softmax(0)
    kl0 = -math.log(float(p0[3]))  # one-hot target: KL = -log p(pnr)
    kl1 = 0.0  # uniform prediction of a uniform target
    torch.testing.assert_close(crit.loss_pnr(out, batch), torch.tensor((kl0 + kl1) / 2), rtol=1e-5, atol=1e-6)


def test_pnr_target_of_negatives_is_uniform_and_kl_is_minimal_there():
    target = uniform_pnr(T)
    assert torch.allclose(target, torch.full((T,), 0.25))
    crit = TFDCriterion(tiny_config(tasks="time"))
    batch = {"pnr_target": target[None], "pnr_mask": torch.tensor([True])}
    flat = crit.loss_pnr({"pnr_logits": torch.zeros(1, T)}, batch)
    peaked = crit.loss_pnr({"pnr_logits": torch.tensor([[4.0, 0, 0, 0]])}, batch)
    assert float(flat) == pytest.approx(0.0, abs=1e-6) and float(peaked) > 0.5


def test_scod_loss_by_hand():
    cfg = tiny_config(tasks="spatial", num_scod_tokens=2, scod_classes=["hand", "object_of_change"])
    crit = TFDCriterion(cfg)
    logits = torch.tensor([[[0.0, 3.0, 0.0], [0.0, 0.0, 3.0]]])  # token 0 says object, token 1 says no-object
    boxes = torch.tensor([[[0.5, 0.5, 0.2, 0.2], [0.1, 0.1, 0.1, 0.1]]])
    target = torch.tensor([[0.55, 0.5, 0.2, 0.2]])
    packed = pack_boxes(target, torch.tensor([1]), max_boxes=2)
    batch = {"scod_mask": torch.tensor([True]), "clip_id": ["c"], **{k: v[None] for k, v in packed.items()}}
    parts = crit.loss_scod({"scod_logits": logits, "scod_boxes": boxes}, batch)
    # matching: token 0 (object, close box) <- the target; token 1 -> no-object
    w = torch.tensor([1.0, 1.0, 0.1])
    lp = logits[0].log_softmax(-1)
    ce = -(w[1] * lp[0, 1] + w[2] * lp[1, 2]) / (w[1] + w[2])
    l1 = (boxes[0, 0] - target[0]).abs().sum()
    giou = generalized_box_iou(
        box_convert(boxes[0, :1], "cxcywh", "xyxy"), box_convert(target, "cxcywh", "xyxy")
    )[0, 0]
    torch.testing.assert_close(parts["scod_ce"], ce)
    torch.testing.assert_close(parts["scod_l1"], l1)
    torch.testing.assert_close(parts["scod_giou"], 1 - giou)
    assert set(parts) == {"scod_ce", "scod_l1", "scod_giou"}  # unweighted: the weights join in `forward`
    total, terms = crit({"scod_logits": logits, "scod_boxes": boxes}, batch)
    torch.testing.assert_close(terms["scod"], ce + 5 * l1 + 2 * (1 - giou))
    torch.testing.assert_close(terms["weighted_scod"], 0.5 * terms["scod"])  # s = 0
    torch.testing.assert_close(total, terms["weighted_scod"])


def test_uncertainty_weighting_formula_and_gradients():
    weighting = UncertaintyWeighting(("oscc", "pnr"), init=0.3)
    losses = {"oscc": torch.tensor(2.0), "pnr": torch.tensor(0.5)}
    total = weighting(losses)
    expected = sum(0.5 * math.exp(-0.3) * v + 0.5 * 0.3 for v in (2.0, 0.5))
    assert float(total.detach()) == pytest.approx(expected)
    assert weighting.sigmas()["oscc"] == pytest.approx(math.exp(0.15))

    model = TFDModel(TFDEncoder.from_backbone("r3m-resnet18", image_size=32), tiny_config())
    crit = TFDCriterion(model.config)
    batch = make_batch()
    opt = torch.optim.SGD(list(model.parameters()) + list(crit.parameters()), lr=0.1)
    before = {t: float(s) for t, s in crit.weighting.log_vars.items()}
    loss, _ = crit(model(batch["frames"], batch["keyframe"]), batch)
    loss.backward()
    assert all(s.grad is not None and float(s.grad) != 0 for s in crit.weighting.log_vars.values())
    opt.step()
    assert all(float(crit.weighting.log_vars[t]) != before[t] for t in before)  # the sigmas move


def test_masks_exclude_unlabelled_tasks():
    crit = TFDCriterion(tiny_config())
    batch = make_batch(
        masks={
            "oscc": [True, False, False, False],
            "pnr": [False, True, False, False],
            "scod": [False, False, False, True],
        }
    )
    g = torch.Generator().manual_seed(0)
    out = {
        "oscc_logits": torch.randn(4, 2, generator=g),
        "pnr_logits": torch.randn(4, T, generator=g),
        "scod_logits": torch.randn(4, 8, 3, generator=g),
        "scod_boxes": torch.rand(4, 8, 4, generator=g) * 0.5 + 0.25,
    }
    _, terms = crit(out, batch)
    changed = {k: v.clone() for k, v in out.items()}
    changed["oscc_logits"][1:] = 100.0  # predictions of unlabelled samples must not matter
    changed["pnr_logits"][[0, 2, 3]] = -50.0
    changed["scod_logits"][:3] = 7.0
    changed["scod_boxes"][:3] = 0.9
    _, terms2 = crit(changed, batch)
    for key in terms:
        torch.testing.assert_close(terms[key], terms2[key])
    only_scod = make_batch(masks={"oscc": [False] * 4, "pnr": [False] * 4})
    _, terms3 = crit(out, only_scod)
    assert set(terms3) == {"scod", "scod_ce", "scod_l1", "scod_giou", "weighted_scod"}
    with pytest.raises(ValueError, match=r"no sample of this batch is labelled for any of the tasks"):
        crit(out, make_batch(masks={"oscc": [False] * 4, "pnr": [False] * 4, "scod": [False] * 4}))


# -------------------------------------------------------------------------------------------- decoder & model
def test_decoder_structure_and_task_subsets():
    full = TaskFusionDecoder(tiny_config())
    assert full.num_tokens == 10 and full.query_embed.shape == (10, 32)
    time = TaskFusionDecoder(tiny_config(tasks="time"))
    spatial = TaskFusionDecoder(tiny_config(tasks="spatial"))
    assert time.num_tokens == 2 and spatial.num_tokens == 8
    assert not [n for n, _ in time.named_parameters() if "scod" in n or "cross_space" in n]
    assert not [n for n, _ in spatial.named_parameters() if "oscc" in n or "pnr" in n or "cross_time" in n]
    # per-token heads: the 8 SCOD tokens have 8 different class heads (the paper's "10 MLPs")
    assert full.scod_class_head.weight.shape == (8, 32, 3)
    model = TFDModel(TFDEncoder.from_backbone("r3m-resnet18", image_size=32), tiny_config(tasks="time"))
    assert model.spatial is None and model.temporal is not None
    out = model(torch.randint(0, 256, (2, T, 3, 32, 32), dtype=torch.uint8))
    assert set(out) == {"oscc_logits", "pnr_logits"}
    loss, terms = TFDCriterion(model.config)(out, make_batch(n=2))
    loss.backward()
    used = {n for n, p in model.named_parameters() if p.grad is not None}
    assert not [n for n in used if "scod" in n or "spatial" in n]
    spatial_model = TFDModel(
        TFDEncoder.from_backbone("r3m-resnet18", image_size=32), tiny_config(tasks="spatial")
    )
    assert spatial_model.temporal is None and set(
        spatial_model(out_frames := torch.rand(2, T, 3, 32, 32))
    ) == {"scod_logits", "scod_boxes"}
    assert out_frames.shape[1] == T


def test_keyframe_chooses_the_frame_scod_tokens_see():
    model = TFDModel(
        TFDEncoder.from_backbone("mvp-vits16", image_size=32), tiny_config(tasks="spatial")
    ).eval()
    frames = torch.rand(1, T, 3, 32, 32)
    with torch.no_grad():
        a = model(frames, torch.tensor([0]))["scod_boxes"]
        frames2 = frames.clone()
        frames2[:, 3] = torch.rand(3, 32, 32)  # change a frame the SCOD tokens do not look at
        b = model(frames2, torch.tensor([0]))["scod_boxes"]
        c = model(frames2, torch.tensor([3]))["scod_boxes"]
    torch.testing.assert_close(a, b)  # image encoder: keyframe 0 alone feeds h_s
    assert not torch.allclose(a, c)


def test_bad_clips_are_named():
    model = TFDModel(TFDEncoder.from_backbone("r3m-resnet18", image_size=32), tiny_config())
    with pytest.raises(ValueError, match=r"clips have T=5 frames but the model was built for T=4"):
        model(torch.rand(1, 5, 3, 32, 32))
    with pytest.raises(ValueError, match=r"`keyframe` must hold 1 indices in \[0, 4\)"):
        model(torch.rand(1, T, 3, 32, 32), torch.tensor([4]))
    with pytest.raises(ValueError, match=r"`tasks` must be one of"):
        tiny_config(tasks="both")
    with pytest.raises(ValueError, match=r"exceeds what the TimeSformer takes \(2\)"):
        TFDModel(TFDEncoder.from_backbone("egovlp-timesformer", image_size=32, num_frames=2), tiny_config())


@pytest.mark.parametrize(
    "backbone, freeze",
    [("r3m-resnet18", False), ("mvp-vits16", True), ("egovlp-timesformer", True)],
    ids=["resnet18-finetuned", "vits16-frozen", "timesformer-frozen"],
)
def test_tiny_model_overfits_one_batch(backbone, freeze):
    """All three losses fall by more than 90 % within 100 steps (here after 20-28; the loop stops there). The
    ViT and TimeSformer runs freeze the encoder (the decoder and adapters still have to fit) to keep the CPU
    time of the suite reasonable; ResNet-18 trains end to end."""
    torch.manual_seed(0)
    enc = TFDEncoder.from_backbone(backbone, image_size=32, num_frames=T)
    if freeze:
        enc.requires_grad_(False)
    model = TFDModel(enc, tiny_config()).train()
    crit = TFDCriterion(model.config)
    batch = make_batch()
    params = [p for p in list(model.parameters()) + list(crit.parameters()) if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=3e-3)
    first = None
    for _ in range(100):
        loss, terms = crit(model(batch["frames"], batch["keyframe"]), batch)
        last = {k: float(v) for k, v in terms.items()}
        first = first or last
        if all(last[task] < 0.1 * first[task] for task in ("oscc", "pnr", "scod")):
            break
        opt.zero_grad()
        loss.backward()
        opt.step()
    for task in ("oscc", "pnr", "scod"):
        assert last[task] < 0.1 * first[task], (task, first[task], last[task])
    # After ~25 steps BatchNorm's running statistics still lag the batch statistics the loss was measured with
    # (ResNet-18 end to end: eval-mode predictions then hang on rounding, and failed on one CPU type with one
    # thread); recalibrate them on the batch, a cumulative average of one pass, before predicting in eval mode
    batch_norms = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    for m in batch_norms:
        m.reset_running_stats()
        m.momentum = None
    with torch.no_grad():
        if batch_norms:
            model(batch["frames"], batch["keyframe"])
        model.eval()
        assert model(batch["frames"], batch["keyframe"])["oscc_logits"].argmax(-1).tolist() == [1, 0, 1, 0]


# ---------------------------------------------------------------------------------------------- criterion API
def _outputs(n: int = 4, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        "oscc_logits": torch.randn(n, 2, generator=g),
        "pnr_logits": torch.randn(n, T, generator=g),
        "scod_logits": torch.randn(n, 8, 3, generator=g),
        "scod_boxes": torch.rand(n, 8, 4, generator=g) * 0.5 + 0.25,
    }


def test_weighted_terms_are_each_tasks_share_of_the_total():
    crit = TFDCriterion(tiny_config(init_log_var=0.3))
    total, terms = crit(_outputs(), make_batch())
    assert set(terms) == {
        *("oscc", "pnr", "scod", "scod_ce", "scod_l1", "scod_giou"),
        *("weighted_oscc", "weighted_pnr", "weighted_scod"),
    }
    for task in ("oscc", "pnr", "scod"):
        torch.testing.assert_close(terms[f"weighted_{task}"], 0.5 * math.exp(-0.3) * terms[task] + 0.15)
    torch.testing.assert_close(total, terms["weighted_oscc"] + terms["weighted_pnr"] + terms["weighted_scod"])
    weights = {"ce": 1.0, "l1": 5.0, "giou": 2.0}
    torch.testing.assert_close(terms["scod"], sum(w * terms[f"scod_{k}"] for k, w in weights.items()))


def test_task_weights_multiply_each_task_loss_inside_the_uncertainty_weighting():
    plain = TFDCriterion(tiny_config(init_log_var=0.3))
    crit = TFDCriterion(tiny_config(init_log_var=0.3, pnr_weight=3.0, scod_weight=0.5))
    _, base = plain(_outputs(), make_batch())
    total, terms = crit(_outputs(), make_batch())
    for task, w in (("oscc", 1.0), ("pnr", 3.0), ("scod", 0.5)):
        torch.testing.assert_close(terms[task], base[task])  # the logged L_i stay unweighted
        torch.testing.assert_close(terms[f"weighted_{task}"], 0.5 * math.exp(-0.3) * w * base[task] + 0.15)
    torch.testing.assert_close(total, terms["weighted_oscc"] + terms["weighted_pnr"] + terms["weighted_scod"])
    time_only = TFDCriterion(tiny_config(tasks="time", pnr_weight=3.0))
    assert time_only.weighting.weights == {"oscc": 1.0, "pnr": 3.0}
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="`pnr_weight` must be > 0"):
            tiny_config(pnr_weight=bad)


def test_num_boxes_is_reduced_once_per_call_even_without_scod_samples():
    """`reduce_sum` is a collective: it runs on every call, also when this process has no SCOD sample."""
    calls = []

    def reduce_sum(t: torch.Tensor) -> torch.Tensor:
        calls.append(float(t))
        return t * 3  # as if two other processes held as many boxes

    crit = TFDCriterion(tiny_config(), reduce_sum=reduce_sum, world_size=3)
    _, terms = crit(_outputs(), make_batch())
    torch.testing.assert_close(
        terms["scod_l1"], TFDCriterion(tiny_config())(_outputs(), make_batch())[1]["scod_l1"]
    )
    assert calls == [4.0]  # 1 + 2 + 0 + 1 boxes
    _, terms = crit(_outputs(), make_batch(masks={"scod": [False] * 4}))
    assert calls == [4.0, 0.0] and "scod" not in terms
    with pytest.raises(ValueError, match=r"`world_size`=2 needs `reduce_sum`"):
        TFDCriterion(tiny_config(), world_size=2)
    time_only = TFDCriterion(tiny_config(tasks="time"), reduce_sum=reduce_sum, world_size=3)
    time_only(_outputs(), make_batch())
    assert len(calls) == 2  # no SCOD task on any process: no collective


def test_annotated_frames_without_boxes_give_zero_box_terms_and_gradients():
    crit = TFDCriterion(tiny_config(tasks="spatial"))
    out = {k: v.requires_grad_(True) for k, v in _outputs().items() if k.startswith("scod")}
    loss, terms = crit(out, make_batch(scod_boxes=[[], [], [], []]))
    assert float(terms["scod_l1"].detach()) == float(terms["scod_giou"].detach()) == 0.0
    assert float(terms["scod_ce"].detach()) > 0
    loss.backward()
    assert out["scod_logits"].grad.abs().sum() > 0


# --------------------------------------------------------------------------------------------------- aux loss
def test_aux_loss_adds_per_layer_scod_terms_with_gradients():
    torch.manual_seed(0)
    cfg = tiny_config(num_layers=3, aux_loss=True)
    model = TFDModel(TFDEncoder.from_backbone("r3m-resnet18", image_size=32), cfg).train()
    batch = make_batch()
    out = model(batch["frames"], batch["keyframe"])
    assert len(out["aux_outputs"]) == 2
    for aux in out["aux_outputs"]:
        assert aux["scod_logits"].shape == (4, 8, 3) and aux["scod_boxes"].shape == (4, 8, 4)
    crit = TFDCriterion(cfg)
    loss, terms = crit(out, batch)
    aux_keys = {f"scod_{k}_{i}" for k in ("ce", "l1", "giou") for i in range(2)}
    assert aux_keys <= set(terms) and all(torch.isfinite(terms[k]) for k in aux_keys)
    weights = {"ce": 1.0, "l1": 5.0, "giou": 2.0}
    expected = sum(w * terms[f"scod_{k}{s}"] for s in ("", "_0", "_1") for k, w in weights.items())
    torch.testing.assert_close(terms["scod"], expected)
    # the first layer's aux terms reach that layer (and the shared heads), not the later layers
    first = sum(terms[f"scod_{k}_0"] for k in weights)
    params = dict(model.decoder.named_parameters())
    grads = torch.autograd.grad(
        first,
        [
            params["layers.0.ffn.0.weight"],
            params["layers.2.ffn.0.weight"],
            params["scod_box_head.layers.0.weight"],
        ],
        allow_unused=True,
        retain_graph=True,
    )
    assert grads[0] is not None and grads[0].abs().sum() > 0 and grads[2].abs().sum() > 0
    assert grads[1] is None or grads[1].abs().sum() == 0
    loss.backward()
    assert model.decoder.layers[0].ffn[0].weight.grad.abs().sum() > 0
    assert "aux_outputs" not in model.eval()(batch["frames"], batch["keyframe"])  # training signal only


def test_aux_loss_off_changes_nothing():
    """With the flag off the decoder's outputs, the terms and the parameters are exactly today's; the flag
    adds no parameter, so the same seed gives the same main outputs either way."""
    batch = make_batch()
    h_t, h_s = torch.randn(4, T, 32), torch.randn(4, 16, 32)
    results = {}
    for flag in (False, True):
        torch.manual_seed(0)
        decoder = TaskFusionDecoder(tiny_config(aux_loss=flag)).train()
        results[flag] = (decoder.state_dict(), decoder(h_t, None, h_s, None))
    (sd_off, out_off), (sd_on, out_on) = results[False], results[True]
    assert set(out_off) == {"oscc_logits", "pnr_logits", "scod_logits", "scod_boxes"}
    assert sd_off.keys() == sd_on.keys() and all(torch.equal(sd_off[k], sd_on[k]) for k in sd_off)
    for key in out_off:
        assert torch.equal(out_off[key], out_on[key]), key
    _, terms = TFDCriterion(tiny_config())(out_off, batch)
    assert set(terms) == {"oscc", "pnr", "scod", "scod_ce", "scod_l1", "scod_giou"} | {
        f"weighted_{t}" for t in ("oscc", "pnr", "scod")
    }


# ---------------------------------------------------------------------------------------------------- options
def test_pre_norm_decoder_trains_and_differs_from_post_norm():
    h_t, h_s = torch.randn(2, T, 32), torch.randn(2, 16, 32)
    outs = {}
    for norm_first in (False, True):
        torch.manual_seed(0)
        decoder = TaskFusionDecoder(tiny_config(norm_first=norm_first))
        out = decoder(h_t, None, h_s, None)
        outs[norm_first] = out
    assert isinstance(decoder.final_norm, torch.nn.LayerNorm)
    sum(v.sum() for v in outs[True].values()).backward()
    assert all(p.grad is not None for n, p in decoder.named_parameters() if "norm1" in n or "final_norm" in n)
    assert not torch.allclose(outs[True]["scod_boxes"], outs[False]["scod_boxes"])


def test_timesformer_cls_plus_frames_gives_one_plus_t_temporal_tokens():
    enc = TFDEncoder.from_backbone("egovlp-timesformer", image_size=32, num_frames=T)
    model = TFDModel(enc, tiny_config(video_h_t="cls+frames", tasks="time")).eval()
    with torch.no_grad():
        h_t, pos_t = model.temporal(model.encoder.encode_clips(torch.rand(2, T, 3, 32, 32)))
        out = model(torch.rand(2, T, 3, 32, 32))
    assert h_t.shape == (2, 1 + T, 32) and pos_t.shape == (1, 1 + T, 32)
    assert out["pnr_logits"].shape == (2, T)
