"""The names of the two methods casa registers with nerfstudio, declared once (standard library only, so that the
command line can name them without importing nerfstudio). pyproject.toml's ``nerfstudio.method_configs`` entry
points register the same two (tests/test_registration.py checks it)."""

#: the baseline (MonoSDF's recipe on nerfstudio's NeuS density) and the full method (CALADT + SAUA)
MONOSDF, CASA_SDF = "casa-monosdf", "casa-sdf"
METHODS = (MONOSDF, CASA_SDF)

__all__ = ["CASA_SDF", "METHODS", "MONOSDF"]
