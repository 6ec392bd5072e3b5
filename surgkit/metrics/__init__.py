"""surgkit.metrics"""
