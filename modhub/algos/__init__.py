"""Training recipes (DQL, EDP, IDQL, IQL/TD critics): one short, readable file each over shared primitives."""
