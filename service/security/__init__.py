"""Who may do what, and how much: API keys and roles, pre-routing guards, rate limits, admission."""
