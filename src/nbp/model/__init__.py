"""nbp.model"""
