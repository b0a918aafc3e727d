"""The ./omni tool. Parsers live here; the work lives in the modules they call."""
