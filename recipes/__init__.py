"""SVI training recipes, one per experiment; installed as ``lgssm_ppl.recipes``."""
