"""stereomamba.ops"""
