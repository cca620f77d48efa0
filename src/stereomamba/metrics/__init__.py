"""stereomamba.metrics"""
