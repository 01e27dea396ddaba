"""Demo checkpoints shipped with the repository (models/demo/) so `lorel serve --demo` plans on a fresh clone."""

from .models import DEMO_DTYPES, DEMO_MODELS_DIR, DemoModelsError, demo_model_paths, export_demo_models

__all__ = ["DEMO_DTYPES", "DEMO_MODELS_DIR", "DemoModelsError", "demo_model_paths", "export_demo_models"]
