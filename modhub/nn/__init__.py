"""Networks: denoisers (DQL, IDQL) and critics (twin Q, V), each rebuilt from its config alone.

Import from the submodules (``modhub.nn.denoisers``, ``modhub.nn.critics``, ``modhub.nn.build``);
this package file stays empty so importing one network does not import them all.
"""
