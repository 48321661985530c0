"""Scene data layer: schema, sources (highway-env, CommonRoad), datasets on disk, style statistics.

Knows nothing of models.
"""

from trajhf_rl.data.dataset import DatasetError, SceneDataset, write_dataset
from trajhf_rl.data.schema import SceneSchema, SchemaError, empty_scenes, validate

__all__ = ["DatasetError", "SceneDataset", "SceneSchema", "SchemaError", "empty_scenes", "validate", "write_dataset"]
