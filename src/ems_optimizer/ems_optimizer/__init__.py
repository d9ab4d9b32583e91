"""Fixed Horizon Control of the community batteries with CasADi."""
