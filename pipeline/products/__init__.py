"""What a published version gives a user: corrected plots, the consistency figure, the report."""
