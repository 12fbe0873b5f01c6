"""Built-in data files of remsa-tune (installed as the package remsa_tune.data)."""
