"""Input formats: CSV and Parquet plot logs, ASTERIX CAT048/CAT034 data blocks and captures."""
