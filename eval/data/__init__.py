"""Data: demonstration datasets, the prompt tokenizer, video QA clips."""
