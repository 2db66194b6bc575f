"""SCEW-YOLOv8 / YOLOv8n model definitions (pure PyTorch, no Zenoh)."""
