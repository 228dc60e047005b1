"""API keys: who is calling, and which policies, decisions and jobs are theirs."""
