"""A drop-in for Azure Personalizer's Rank and Reward API (docs/personalizer.md)."""
