"""How a critic steers a diffusion model: training-time Q losses and inference-time strategies.

Submodules: ``critic`` (the critic protocol, capabilities, requirement checks), ``losses``
(DQL's chain Q-loss, EDP's one-step Q-loss), ``inference`` (candidate selection, the paper's
gradient shift, double guidance). Every strategy declares ``requires``: one set of capability
strings per critic it takes, which the composer compares with what a guidance artifact offers.
"""
