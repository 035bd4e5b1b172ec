"""Generated protobuf code of proto/ (do not edit; `python proto/generate.py`)."""
