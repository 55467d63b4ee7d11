import numpy as np
import pytest
import torch

from workbench.agent.positives import SIGMA_ACT, acc_positive_mask, act_positive_mask, positive_fraction


def test_act_sigma_boundaries_are_strict():
    a = np.array([0.0])
    b = np.array([0.0, 0.0399, 0.04, 0.0401, -0.0399, -0.04])
    assert act_positive_mask(a, b).tolist() == [[True, True, False, False, True, False]]
    assert SIGMA_ACT == 0.04


def test_act_boundary_does_not_depend_on_float_rounding():
    # 0.30 - 0.26 is 0.03999999999999998 in float64: still exactly sigma, so a negative.
    assert not act_positive_mask([0.30], [0.26])[0, 0]
    assert not act_positive_mask(np.float32([0.30]), np.float32([0.26]))[0, 0]
    assert act_positive_mask([0.30], [0.2601])[0, 0]


def test_act_custom_sigma_and_self_mask():
    m = act_positive_mask([0.0, 0.05, 0.5], sigma=0.1)
    assert m.shape == (3, 3)
    assert m.tolist() == [[True, True, False], [True, True, False], [False, False, True]]
    with pytest.raises(ValueError):
        act_positive_mask([0.0], sigma=0.0)


def test_elementwise_mode():
    assert act_positive_mask([0.0, 0.1], [0.01, 0.2], pairwise=False).tolist() == [True, False]
    assert acc_positive_mask([True, False], [True, True], pairwise=False).tolist() == [True, False]
    with pytest.raises(ValueError):
        act_positive_mask(np.zeros((2, 2)), np.zeros(2))


def test_acc_mask_both_or_neither():
    m = acc_positive_mask([True, False, 1, 0], [True, False])
    assert m.tolist() == [[True, False], [False, True], [True, False], [False, True]]


def test_torch_inputs_give_torch_masks_equal_to_numpy():
    s = torch.tensor([0.0, 0.03, 0.2, -0.5])
    b = torch.tensor([True, False, False, True])
    mt = act_positive_mask(s, s)
    assert isinstance(mt, torch.Tensor) and mt.dtype == torch.bool
    assert mt.tolist() == act_positive_mask(s.numpy(), s.numpy()).tolist()
    ma = acc_positive_mask(b)
    assert isinstance(ma, torch.Tensor) and ma.tolist() == acc_positive_mask(b.numpy()).tolist()


def test_positive_fraction_excludes_the_diagonal():
    m = act_positive_mask([0.0, 0.01, 0.5, 0.51])
    assert positive_fraction(m) == pytest.approx(1 / 3)
    assert positive_fraction(torch.as_tensor(m)) == pytest.approx(1 / 3)
    assert positive_fraction(m, exclude_self=False) == pytest.approx(0.5)


def test_chance_p_at_1_by_hand():
    from workbench.agent.positives import chance_p_at_1

    steer = [0.0, 0.0, 0.1, 0.0, 0.5]
    brake = [True, False, False, False, False]
    episodes = ["A", "A", "A", "B", "B"]
    # ACT: A's queries see B = [0.0, 0.5]: 1/2, 1/2, 0; B's see A = [0, 0, 0.1]: 2/3, 0.
    assert chance_p_at_1(steer, episodes) == pytest.approx((0.5 + 0.5 + 0 + 2 / 3 + 0) / 5)
    # ACC: A0 brakes, B never: 0; A1, A2: 1; B's see A = [T, F, F]: 2/3, 2/3.
    assert chance_p_at_1(brake, episodes, space="acc") == pytest.approx((0 + 1 + 1 + 2 / 3 + 2 / 3) / 5)
    # One episode: no bank outside it. A separate bank: every entry counts.
    assert chance_p_at_1([0.0, 0.1], ["A", "A"]) is None
    assert chance_p_at_1([0.0, 0.3], ["q", "q"], [0.01, 0.26, 0.5, 0.0], ["t1", "t1", "t2", "t2"]) == \
        pytest.approx((2 / 4 + 0 / 4) / 2)  # 0.30 - 0.26 is sigma: a negative, as in the mask
    # sigma 0.2: A's queries 1/2 each (0.5 is too far), B0 sees all of A (3/3), B1 none.
    assert chance_p_at_1(steer, episodes, sigma=0.2) == pytest.approx((0.5 + 0.5 + 0.5 + 1 + 0) / 5)
    with pytest.raises(ValueError, match="space"):
        chance_p_at_1(steer, episodes, space="steer")


def test_chance_p_at_1_equals_brute_force_on_a_large_set():
    from workbench.agent.positives import chance_p_at_1

    rng = np.random.default_rng(3)
    n = 3000
    steer = np.round(rng.normal(0, 0.05, n), 3)  # many ties and exact sigma differences
    ep = rng.integers(0, 40, n)
    other = ep[:, None] != ep[None, :]
    expect = ((act_positive_mask(steer) & other).sum(1) / other.sum(1)).mean()
    assert chance_p_at_1(steer, ep) == pytest.approx(expect, abs=1e-12)
    brake = rng.random(n) < 0.2
    expect = ((acc_positive_mask(brake) & other).sum(1) / other.sum(1)).mean()
    assert chance_p_at_1(brake, ep, space="acc") == pytest.approx(expect, abs=1e-12)
