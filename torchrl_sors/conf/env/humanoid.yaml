# @package env
name: humanoid
id: Humanoid-v5
delay: 20
