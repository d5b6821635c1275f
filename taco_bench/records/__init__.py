"""Result records: their types and JSON (types.py), the files they bind (evidence_files.py),
the protocols' metrics and statistics over them, and what a record says about its run."""
