"""The papers' losses mined inside a batch: zero when places are well separated, positive when they are not,
gradients that pull positives together and push negatives apart; mining masks from poses."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lpr_core.train.losses import LOSSES, LossConfig, compute_loss

# four places, two views each: rows 2k and 2k + 1 are the same place
PLACES = np.repeat(np.arange(4), 2)
POSITIVE = torch.from_numpy((PLACES[:, None] == PLACES[None, :]) & ~np.eye(8, dtype=bool))
NEGATIVE = torch.from_numpy(PLACES[:, None] != PLACES[None, :])
CONFIGS = {
    "triplet": LossConfig("triplet", margin=0.2),
    "hard_quadruplet": LossConfig("hard_quadruplet", margin=0.5, second_margin=0.2),
    "lazy_quadruplet": LossConfig("lazy_quadruplet", margin=0.5, second_margin=0.2),
    "contrastive": LossConfig("contrastive", margin=1.0),
    "truncated_smooth_ap": LossConfig("truncated_smooth_ap", tau=0.01, positives_per_query=4),
}


def test_every_loss_is_tested():
    assert set(CONFIGS) == set(LOSSES)


def separated() -> torch.Tensor:
    """Each place far from the others (distance >= 10), its two views 0.01 apart."""
    centres = torch.eye(4) * 10
    return torch.stack([centres[p] + 0.01 * (i % 2) for i, p in enumerate(PLACES)])


@pytest.mark.parametrize("name", list(CONFIGS))
def test_well_separated_places_cost_nothing(name):
    loss, _ = compute_loss(separated(), POSITIVE, NEGATIVE, CONFIGS[name])
    assert float(loss) == pytest.approx(0.0, abs=1e-4)


@pytest.mark.parametrize("name", list(CONFIGS))
def test_confused_places_cost_and_the_gradient_separates_them(name):
    torch.manual_seed(0)
    e = torch.nn.functional.normalize(torch.randn(8, 16), dim=1).requires_grad_(True)
    optimiser = torch.optim.SGD([e], lr=0.05)
    first, _ = compute_loss(e, POSITIVE, NEGATIVE, CONFIGS[name])
    assert float(first.detach()) > 0
    for _ in range(50):
        optimiser.zero_grad()
        loss, _ = compute_loss(e, POSITIVE, NEGATIVE, CONFIGS[name])
        loss.backward()
        optimiser.step()
    d = torch.cdist(e.detach(), e.detach())
    assert float(loss) < float(first)
    assert d[POSITIVE].mean() < d[NEGATIVE].mean()


def test_smooth_ap_is_one_minus_average_precision_when_sharp():
    # query 0: its positive (1) ranks second behind a negative (2): AP = 1/2 for the query
    e = torch.tensor([[0.0], [2.0], [1.0]])
    positive = torch.tensor([[False, True, False], [True, False, False], [False, False, False]])
    negative = torch.tensor([[False, False, True], [False, False, True], [True, True, False]])
    loss, _ = compute_loss(e, positive, negative, LossConfig("truncated_smooth_ap", tau=1e-4, positives_per_query=1))
    # query 0: AP 1/2; query 1 (positive 0 at distance 2, negative 2 at distance 1): AP 1/2
    assert float(loss) == pytest.approx(0.5, abs=1e-3)


def test_pair_masks_come_from_positions_with_an_ignored_band():
    from lpr_core.datasets.base import PlaceSequence
    from lpr_core.datasets.mining import PlaceIndex

    class Line(PlaceSequence):
        def __init__(self, name: str, group: str, xs: list[float]) -> None:
            self.name, self.group = name, group
            self.stamps_ns = np.arange(len(xs), dtype=np.int64) * 10**9
            self.poses = np.tile(np.eye(4), (len(xs), 1, 1))
            self.poses[:, 0, 3] = xs

        def scan(self, i):  # not used by mining
            raise NotImplementedError

    index = PlaceIndex([Line("a", "world", [0, 2, 10, 40]), Line("b", "other", [0])], positive_m=3, negative_m=20)
    positive, negative = index.pair_masks([0, 1, 2, 3, 4])
    assert positive[0, 1] and not positive[0, 2] and not negative[0, 2]  # 10 m: neither (the margin)
    assert negative[0, 3] and negative[0, 4] and not positive[0, 4]  # 40 m, and another world at the same coordinates
    assert list(index.positives(0)) == [1]
    batches = index.batches(4, np.random.default_rng(0))
    assert all(len(b) == 4 for b in batches) and batches


def test_one_sequence_batches_take_their_negatives_from_the_same_drive():
    from lpr_core.datasets.base import PlaceSequence
    from lpr_core.datasets.mining import PlaceIndex

    class Drive(PlaceSequence):
        def __init__(self, name: str) -> None:
            xs = np.arange(0.0, 200.0, 1.0)
            self.name, self.group = name, name
            self.stamps_ns = np.arange(len(xs), dtype=np.int64) * 10**9
            self.poses = np.tile(np.eye(4), (len(xs), 1, 1))
            self.poses[:, 0, 3] = xs

        def scan(self, i):
            raise NotImplementedError

    index = PlaceIndex([Drive(f"drive{k}") for k in range(4)], positive_m=3, negative_m=20)
    mixed = index.batches(16, np.random.default_rng(0))
    single = index.batches(16, np.random.default_rng(0), one_sequence=True)
    assert len(single) == len(mixed) == 100  # 800 anchors, 8 per batch, each once
    assert sorted(batch[k] for batch in single for k in range(0, 16, 2)) == list(range(800))  # anchors, each once
    assert all(len({int(index.sequence_of[i]) for i in b}) == 1 for b in single)
    assert sum(len({int(index.sequence_of[i]) for i in b}) == 1 for b in mixed) == 0
    _, negative = index.pair_masks(single[0])
    assert negative.any()  # places of the same drive more than 20 m apart


def test_drifting_pseudo_labels_keep_positives_close_in_time_and_widen_the_negative_margin():
    from lpr_core.datasets.base import PlaceSequence
    from lpr_core.datasets.mining import PlaceIndex

    class Odometry(PlaceSequence):
        """A 1 km out-and-back drive with odometry poses (kiss-icp-like): 2 % drift, positives within 10 s."""

        max_positive_gap_s = 10.0
        drift_fraction = 0.02

        def __init__(self) -> None:
            xs = np.concatenate([np.arange(0, 500, 1.0), np.arange(500, 0, -1.0)])
            self.name, self.group = "odometry", "odometry"
            self.stamps_ns = (np.arange(len(xs)) * 0.1 * 1e9).astype(np.int64)
            self.poses = np.tile(np.eye(4), (len(xs), 1, 1))
            self.poses[:, 0, 3] = xs

        def scan(self, i):
            raise NotImplementedError

    index = PlaceIndex([Odometry()], positive_m=3, negative_m=20)
    assert all(abs(j - 10) <= 3 for j in index.positives(10))  # the return pass is 90 s later: not a positive
    # frame 10 (x=10) and frame 960 (x=40 on the way back, 950 m later): 30 m apart but 19 m of drift margin
    positive, negative = index.pair_masks([10, 960, 20])
    assert not negative[0, 1] and not positive[0, 1]
    assert not negative[0, 2]  # 10 m apart: the ignored band
