"""The DAG stages, one module each."""
