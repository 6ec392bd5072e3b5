"""surgkit.bench"""
