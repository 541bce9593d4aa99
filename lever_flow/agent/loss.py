"""TorchRL's ``DDPGLoss`` and ``TD3Loss`` with the two terms of the HER reference code they lack: targets
clipped to the range of returns, and an L2 penalty on the actor's actions; and, on batches with rows from
demonstrations, the Q-filtered behaviour cloning of Nair et al. 2018."""

from __future__ import annotations

import copy
import warnings

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.objectives import DDPGLoss, TD3Loss
from torchrl.objectives.value import TD0Estimator

from lever_flow.agent.config import AgentConfig
from lever_flow.agent.her import BOOTSTRAP

DEMONSTRATION = "demonstration"  # batch key, [batch] bool: the row was drawn from the demonstrations


def q_filtered_cloning(
    action: torch.Tensor,
    tensordict: TensorDictBase,
    demonstration_value: torch.Tensor,
    policy_value: torch.Tensor,
    q_filter: bool = True,
) -> tuple[torch.Tensor, dict]:
    """Behaviour cloning with the Q-filter (Nair et al. 2018): the mean over the batch's demonstration rows
    of 1[Q(s, a_demo) > Q(s, pi(s))] ||pi(s) - a_demo||^2, with ``action`` = pi(s) and both values from the
    current critic; the filter passes no gradient (without ``q_filter`` every demonstration row is cloned).
    Also the share of demonstration rows it let through."""
    shown = tensordict.get(DEMONSTRATION)
    with torch.no_grad():
        passed = shown & (demonstration_value > policy_value) if q_filter else shown
    squared = (action - tensordict.get("action")).square().sum(-1)
    rows = shown.sum().clamp(min=1)
    loss = (squared * passed).sum() / rows
    return loss, {"bc_loss": loss.detach(), "bc_filter_rate": passed.sum() / rows}


def action_penalty(action: torch.Tensor, l2: tuple[float, float]) -> torch.Tensor:
    """mean(w a^2) over the batch and the action's dimensions, w = ``l2``'s second weight on the last
    dimension (the gripper's command, in the lever task as in Fetch's) and its first on the others."""
    joints, gripper = l2
    weights = torch.tensor([joints] * (action.shape[-1] - 1) + [gripper], dtype=action.dtype)
    return (weights * action.square()).mean()


def target_clip(gamma: float, reward_range: tuple[float, float]) -> tuple[float, float]:
    """Where discounted returns of rewards in ``reward_range`` lie: [-1/(1-gamma), 0] for a -1/0 reward."""
    low, high = reward_range
    return min(low, low / (1.0 - gamma)), max(high, high / (1.0 - gamma))


class ClippedTD0Estimator(TD0Estimator):
    """r + gamma Q'(s', a'), clipped to ``target_clip``: the returns the reward's range allows."""

    def __init__(self, *, target_clip: tuple[float, float], **kwargs):
        super().__init__(**kwargs)
        self.target_clip = target_clip

    def value_estimate(self, tensordict, target_params=None, next_value=None, **kwargs):
        estimate = super().value_estimate(
            tensordict, target_params=target_params, next_value=next_value, **kwargs
        )
        return estimate.clamp(*self.target_clip)


def _clipped_estimator(loss, value_network, config: AgentConfig, reward_range: tuple[float, float]) -> None:
    estimator = ClippedTD0Estimator(
        gamma=config.gamma, value_network=value_network, target_clip=target_clip(config.gamma, reward_range)
    )
    keys = loss.tensor_keys
    estimator.set_keys(
        value=keys.state_action_value, reward=keys.reward, done=keys.done, terminated=keys.terminated
    )
    loss._value_estimator = estimator


def _holding(network: TensorDictModule, params: TensorDictBase) -> TensorDictModule:
    """``network`` with ``params`` as its parameters, for good (the tensors themselves, not copies)."""
    params.to_module(network)
    return network


class HERDDPGLoss(DDPGLoss):
    """Critic: (Q(s, a) - clip(r + gamma Q'(s', pi'(s'))))^2; actor: -Q(s, pi(s)) + mean(l2 pi(s)^2), l2 per
    action dimension (``action_l2``),
    plus ``bc_weight`` times the Q-filtered cloning (``q_filtered_cloning``) on a batch with demonstration
    rows. Target actor and critic are both delayed (Polyak-averaged by ``SoftUpdate``).

    ``DDPGLoss`` keeps the parameters, their targets and the value estimator. The two losses call the
    wrapped networks on tensors rather than through their ``TensorDictModule`` wrappers; the targets are
    networks of their own that hold the target parameters (``SoftUpdate`` moves those in place), and the
    actor's loss freezes the critic instead of swapping detached parameters in: swapping parameters in and
    out cost ~0.6 ms of a ~7 ms update measured alone (issue #4; not measurable in the training loop).
    """

    value_loss_key = "loss_value"

    def __init__(
        self,
        actor: TensorDictModule,
        critic: TensorDictModule,
        config: AgentConfig,
        reward_range: tuple[float, float],
    ):
        super().__init__(actor, critic, delay_actor=True, delay_value=True)
        _clipped_estimator(self, self.actor_critic, config, reward_range)
        self.action_l2 = (config.action_l2, config.gripper_action_l2)
        self.bc_weight, self.q_filter = config.demonstrations.bc_weight, config.demonstrations.q_filter
        # held in a tuple so that they are not registered: their parameters are the loss's target buffers.
        # TorchRL warns when target parameters are read before a ``SoftUpdate`` is made for this loss; the
        # agent makes it right after
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="No target network updater", category=UserWarning)
            self._targets = tuple(
                _holding(copy.deepcopy(network), params).module
                for network, params in (
                    (actor, self.target_actor_network_params),
                    (critic, self.target_value_network_params),
                )
            )

    def _inputs(self, tensordict: TensorDictBase, prefix: tuple = ()) -> tuple[torch.Tensor, torch.Tensor]:
        observation_key, goal_key = self.actor_network.in_keys
        return tensordict.get((*prefix, observation_key)), tensordict.get((*prefix, goal_key))

    def loss_value(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        target_actor, target_critic = self._targets
        with torch.no_grad():
            next_observation, next_goal = self._inputs(tensordict, ("next",))
            next_action = target_actor(next_observation, next_goal)
            next_value = target_critic(next_observation, next_goal, next_action)
            if BOOTSTRAP in tensordict.keys(include_nested=True):  # n-step rows: gamma^m Q'(s_t+m)
                next_value = next_value * tensordict.get(BOOTSTRAP)
            target = self.value_estimator.value_estimate(tensordict, next_value=next_value).squeeze(-1)
        observation, goal = self._inputs(tensordict)
        predicted = self.value_network.module(
            observation, goal, tensordict.get(self.actor_network.out_keys[0])
        ).squeeze(-1)
        return (predicted - target).square().mean(), {
            "pred_value": predicted.detach(),
            "target_value": target,
        }

    def loss_actor(
        self, tensordict: TensorDictBase, demonstration_value: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, dict]:
        """With ``demonstration_value``, Q(s, a) of the batch as the critic's loss computed it, the batch's
        demonstration rows also clone their actions where the critic prefers them."""
        observation, goal = self._inputs(tensordict)
        action = self.actor_network.module(observation, goal)
        critic = self.value_network.module
        critic.requires_grad_(False)  # the critic judges the action but is not moved by this loss
        try:
            q = critic(observation, goal, action).squeeze(-1)
        finally:
            critic.requires_grad_(True)
        loss = -q.mean() + action_penalty(action, self.action_l2)
        if demonstration_value is None:
            return loss, {}
        cloning, info = q_filtered_cloning(action, tensordict, demonstration_value, q.detach(), self.q_filter)
        return loss + self.bc_weight * cloning, info

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        loss_value, info = self.loss_value(tensordict)
        demonstrated = info["pred_value"] if DEMONSTRATION in tensordict.keys() else None
        loss_actor, cloning = self.loss_actor(tensordict, demonstrated)
        return TensorDict(
            {
                "loss_actor": loss_actor,
                "loss_value": loss_value,
                "q_mean": info["pred_value"].mean(),
                **cloning,
            },
            batch_size=[],
        )


class HERTD3Loss(TD3Loss):
    """TD3 (twin critics, target policy smoothing) with the same clipped targets, action penalty and
    Q-filtered cloning (judged by the first critic, as the actor is); the training loop delays the actor's
    updates."""

    value_loss_key = "loss_qvalue"

    def __init__(
        self,
        actor: TensorDictModule,
        critic: TensorDictModule,
        config: AgentConfig,
        reward_range: tuple[float, float],
    ):
        super().__init__(
            actor,
            critic,
            bounds=(-1.0, 1.0),
            policy_noise=config.td3_policy_noise,
            noise_clip=config.td3_noise_clip,
            loss_function="l2",
        )
        _clipped_estimator(self, None, config, reward_range)
        self.action_l2 = (config.action_l2, config.gripper_action_l2)
        self.bc_weight, self.q_filter = config.demonstrations.bc_weight, config.demonstrations.q_filter

    def actor_loss(
        self, tensordict: TensorDictBase, demonstration_value: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, dict]:
        """``demonstration_value``: the first critic's Q(s, a) of the batch, as in ``HERDDPGLoss``."""
        acting = tensordict.select(*self.actor_network.in_keys, strict=False)
        with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
            acting = self.actor_network(acting)
        action = acting.get(self.actor_network.out_keys[0])
        critic_input = acting.select(*self.qvalue_network.in_keys, strict=False).expand(
            self.num_qvalue_nets, *acting.batch_size
        )
        q = self._vmap_qvalue_network00(critic_input, self._cached_detach_qvalue_network_params)
        q_first = q.get(self.tensor_keys.state_action_value)[0].squeeze(-1)  # TD3: the first critic
        loss = -q_first.mean() + action_penalty(action, self.action_l2)
        if demonstration_value is None:
            return loss, {}
        cloning, info = q_filtered_cloning(
            action, tensordict, demonstration_value, q_first.detach(), self.q_filter
        )
        return loss + self.bc_weight * cloning, info

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        if DEMONSTRATION in tensordict.keys():  # the cloning's filter needs the critic's Q(s, a) first
            loss_value, info = self.value_loss(tensordict)
            loss_actor, cloning = self.actor_loss(tensordict, info["pred_value"][0])
        else:
            loss_actor, cloning = self.actor_loss(tensordict)
            loss_value, info = self.value_loss(tensordict)
        return TensorDict(
            {
                "loss_actor": loss_actor,
                "loss_qvalue": loss_value,
                "q_mean": info["pred_value"][0].mean(),
                **cloning,
            },
            batch_size=[],
        )
