"""A taco-bench method plugin in JAX: multi-task SAC (see SUBMITTING.md, "A method in JAX")."""
