"""Networks: denoisers (DQL, IDQL) and critics (twin Q, V), each rebuilt from its config alone."""
