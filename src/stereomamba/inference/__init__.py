"""stereomamba.inference"""
