"""Export: trained artifacts as folders that load without the workbench (``model``: the fast-system LLM)."""
