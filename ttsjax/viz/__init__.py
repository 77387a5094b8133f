"""Figures: top-down maps of episodes and plotting helpers shared by the commands and the experiment scripts."""
