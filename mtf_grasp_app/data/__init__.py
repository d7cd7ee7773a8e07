"""Files -> samples -> arrays -> train/test splits -> robot shares (no Flower import)."""
