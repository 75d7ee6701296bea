import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import Categorical, OneHot
from torchrl.envs.utils import check_env_specs

from gats_rl.conversions import frames_from_gdm
from gats_rl.envs import GATSWorldModelEnv
from gats_rl.models import make_nature_q_network
from gats_rl.planners import TreeSearchPolicy

N_ACTIONS = 3


class ShiftGenerator(torch.nn.Module):
    """Stand-in GDM: the next frame is the newest frame rolled right by `action` pixels, in [-1, 1]."""

    def __init__(self, one_hot):
        super().__init__()
        self.one_hot = one_hot

    def forward(self, pixels, action):
        a = action.to(torch.uint8).argmax(-1) if self.one_hot else action.long()
        last = pixels[..., -1, :, :].float() / 127.5 - 1
        flat = last.reshape(-1, *last.shape[-2:])
        rolled = torch.stack([torch.roll(f, int(s), dims=-1) for f, s in zip(flat, a.reshape(-1))])
        return rolled.reshape(last.shape)


class ActionReward(torch.nn.Module):
    """Stand-in RP: reward +1 for action 1, -1 for action 2, 0 otherwise, as class probabilities."""

    def __init__(self, one_hot):
        super().__init__()
        self.one_hot = one_hot

    def forward(self, action):
        a = action.to(torch.uint8).argmax(-1) if self.one_hot else action.long()
        cls = torch.tensor([1, 2, 0])[a]  # classes (-1, 0, +1)
        probs = torch.nn.functional.one_hot(cls, 3).float()
        return (cls - 1).float().unsqueeze(-1), probs


def make_env(one_hot):
    spec = OneHot(N_ACTIONS, shape=(5, N_ACTIONS)) if one_hot else Categorical(N_ACTIONS, shape=(5,))
    gen = TensorDictModule(ShiftGenerator(one_hot), in_keys=["pixels", "action"], out_keys=["next_frame"])
    rp = TensorDictModule(ActionReward(one_hot), in_keys=["action"], out_keys=["reward", "reward_probs"])
    return GATSWorldModelEnv(gen, rp, spec)


@pytest.mark.parametrize("one_hot", [False, True])
def test_world_model_env_specs_and_any_batch_shape(one_hot):
    env = make_env(one_hot)
    check_env_specs(env)
    pixels = torch.randint(0, 256, (2, 3, 4, 84, 84), dtype=torch.uint8)
    td = env.reset(TensorDict({"pixels": pixels}, [2, 3]))
    idx = torch.randint(N_ACTIONS, (2, 3))
    td["action"] = torch.nn.functional.one_hot(idx, N_ACTIONS).bool() if one_hot else idx
    out = env.step(td)["next"]
    assert out["pixels"].shape == (2, 3, 4, 84, 84) and out["pixels"].dtype == torch.uint8
    assert torch.equal(out["pixels"][..., :3, :, :], pixels[..., 1:, :, :])
    expected = torch.stack([torch.roll(p, int(s), -1) for p, s in zip(pixels[..., -1, :, :].reshape(-1, 84, 84), idx.reshape(-1))])
    assert torch.equal(out["pixels"][..., 3, :, :].reshape(-1, 84, 84), expected)
    assert torch.equal(out["reward"].squeeze(-1), torch.tensor([0.0, 1.0, -1.0])[idx])
    assert out["reward_probs"].shape == (2, 3, 3) and not out["done"].any()


def test_frames_to_uint8_round_trips():
    frames = torch.randint(0, 256, (10, 84, 84), dtype=torch.uint8)
    assert torch.equal(frames_from_gdm(frames.float() / 127.5 - 1), frames)


def test_planner_on_the_world_model_env_matches_a_hand_computed_depth_one_value():
    env = make_env(one_hot=True)
    q = make_nature_q_network(OneHot(N_ACTIONS))
    root = env.reset(TensorDict({"pixels": torch.randint(0, 256, (2, 4, 84, 84), dtype=torch.uint8)}, [2]))
    policy = TreeSearchPolicy(env, q, depth=1, gamma=0.9)
    assert policy.state_keys == ["pixels"]
    out = policy(root.clone())
    for a in range(N_ACTIONS):
        td = root.clone()
        td["action"] = torch.nn.functional.one_hot(torch.full((2,), a), N_ACTIONS).bool()
        nxt = env.step(td)["next"]
        with torch.no_grad():
            expected = nxt["reward"].squeeze(-1) + 0.9 * q(nxt.select("pixels").clone())["action_value"].max(-1).values
        torch.testing.assert_close(out["plan_value"][:, a], expected, atol=1e-5, rtol=1e-5)
    two = TreeSearchPolicy(env, q, depth=2, gamma=0.9, chunk_size=4)(root.clone())
    assert two["plan_value"].shape == (2, 3) and two["action"].shape == (2, 3)


def test_planning_under_bf16_autocast_runs_the_generator_in_bf16_and_keeps_the_values():
    """``model_dtype=torch.bfloat16`` (docs/planner.md): the GDM's convolutions run in
    bf16 inside the search, the values come back float32 and close to the float32 search."""
    from gats_rl.models import make_gdm_generator_module, make_reward_predictor_module

    torch.manual_seed(0)
    gen = make_gdm_generator_module(N_ACTIONS, channels=(8, 8, 16, 16, 32, 32, 32), noise_dim=0).eval()
    rp = make_reward_predictor_module(N_ACTIONS, in_keys=("pixels", "action", "next_frame"), num_cells=(8, 8, 8),
                                      hidden=(16,)).eval()
    env = GATSWorldModelEnv(gen, rp, Categorical(N_ACTIONS))
    q = make_nature_q_network(Categorical(N_ACTIONS)).eval()
    root = TensorDict({"pixels": torch.randint(0, 255, (2, 4, 84, 84), dtype=torch.uint8)}, [2])
    dtypes = []
    hook = gen.module.register_forward_hook(lambda m, i, o: dtypes.append(o.dtype))
    fp32 = TreeSearchPolicy(env, q, depth=2, gamma=0.9)(root.clone())["plan_value"]
    bf16 = TreeSearchPolicy(env, q, depth=2, gamma=0.9, model_dtype=torch.bfloat16)(root.clone())["plan_value"]
    hook.remove()
    assert dtypes[:2] == [torch.float32, torch.float32] and set(dtypes[2:]) == {torch.bfloat16}
    assert bf16.dtype == torch.float32
    torch.testing.assert_close(bf16, fp32, atol=0.05 * float(fp32.abs().max()) + 1e-3, rtol=0)
