"""TorchRL's ``DDPGLoss`` with the two terms of the HER reference code it lacks: target clipping and an
L2 penalty on the actor's actions."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.objectives import DDPGLoss, ValueEstimators
from torchrl.objectives.utils import distance_loss


class HERDDPGLoss(DDPGLoss):
    """Critic: (Q(s, a) - clip(r + gamma Q'(s', pi'(s')), low, high))^2.
    Actor: -Q(s, pi(s)) + action_l2 * mean(pi(s)^2). Target actor and critic are both delayed."""

    def __init__(
        self,
        actor: TensorDictModule,
        critic: TensorDictModule,
        *,
        gamma: float,
        action_l2: float,
        target_clip: tuple[float, float],
    ):
        super().__init__(actor, critic, delay_actor=True, delay_value=True)
        self.make_value_estimator(ValueEstimators.TD0, gamma=gamma)
        self.action_l2 = action_l2
        self.target_clip = target_clip

    def loss_value(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        observed = tensordict.select(*self.value_network.in_keys, strict=False).detach()
        with self.value_network_params.to_module(self.value_network, preserve_module_state=False):
            self.value_network(observed)
        predicted = observed.get(self.tensor_keys.state_action_value).squeeze(-1)
        with torch.no_grad():
            target = self.value_estimator.value_estimate(tensordict, target_params=self._cached_target_params)
            target = target.squeeze(-1).clamp(*self.target_clip)
        loss = distance_loss(predicted, target, loss_function=self.loss_function).mean()
        return loss, {"q_mean": predicted.detach().mean(), "target_mean": target.mean()}

    def loss_actor(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        acting = tensordict.select(*self.actor_in_keys, *self.value_exclusive_keys, strict=False).detach()
        with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
            acting = self.actor_network(acting)
        with self._cached_detached_value_params.to_module(self.value_network, preserve_module_state=False):
            acting = self.value_network(acting)
        action = acting.get(self.actor_network.out_keys[0])
        q = acting.get(self.tensor_keys.state_action_value).squeeze(-1)
        loss = -q.mean() + self.action_l2 * action.square().mean()
        return loss, {}

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        loss_value, value_info = self.loss_value(tensordict)
        loss_actor, _ = self.loss_actor(tensordict)
        return TensorDict({"loss_actor": loss_actor, "loss_value": loss_value, **value_info}, batch_size=[])
