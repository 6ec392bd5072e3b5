"""surgkit.sim"""
