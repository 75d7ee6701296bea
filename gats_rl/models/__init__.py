"""Networks: Q networks now; the GDM generator, critic and reward predictor later."""

from gats_rl.models.q_networks import NatureCNN, make_mlp_q_network, make_nature_q_network, q_actor

__all__ = ["NatureCNN", "make_mlp_q_network", "make_nature_q_network", "q_actor"]
