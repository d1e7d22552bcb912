# @package env
name: halfcheetah
id: HalfCheetah-v5
delay: 20
