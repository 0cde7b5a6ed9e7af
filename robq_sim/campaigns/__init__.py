"""Built-in campaign specs (TOML), loaded by name with :func:`robq_sim.campaign.load_spec`."""
